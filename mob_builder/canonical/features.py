"""The controller's canonical frame and features (paper section 3.2; layout version 1).

Canonical frame of a pose (paper): right = (right hip - left hip) + (right shoulder - left
shoulder) projected on the floor; forward = right turned +90 degrees about z. The frame's
origin is the root's floor point ``(x, y, 0)`` (so heights stay heights), its +y axis is
forward, +x is right, +z is up. ``heading`` is the world angle of forward (rad, from +x).

The controller runs at 10 FPS: every third 30 FPS frame, with all three phase offsets used
as separate runs. For step ``n`` of a run (``dt = 0.1 s``):

* ``x[n]`` pose state in the frame of ``n`` (:data:`STATE_LAYOUT`);
* ``h[n]`` history: step ``n - 1`` seen from the frame of ``n`` (:data:`HISTORY_LAYOUT`);
* ``y[n]`` prediction target: the state of ``n + 1`` in the frame of ``n``, then the goal
  joints of ``n + 2`` in the frame of ``n + 1`` (:data:`TARGET_LAYOUT`);
* ``goal_world[n]`` world positions of the goal joints (root, wrists, feet), from which goal
  targets of earlier steps are made; ``frame[n]`` the canonical frame (origin x, y, heading,
  root height).

Everything is batched torch with any leading dims; the ``*_np`` wrappers take and return
numpy arrays and call the same code, so there is one definition of every feature.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mob_builder.canonical.geometry import (
    axis_angle_to_matrix,
    matrix_to_rot6d,
    rot6d_to_matrix,
    rotation_z,
    wrap_angle,
)
from mob_builder.conventions import (
    BODY_JOINT_NAMES,
    BODY_MIRROR_PERMUTATION,
    CONTROLLER_FPS,
    FOOT_JOINTS,
    GOAL_JOINTS,
)

FEATURE_LAYOUT_VERSION = 1


def layout_version_problem(found: object, what: str) -> str | None:
    """Why ``what`` (windows, statistics, a checkpoint), made with feature layout version ``found``,
    cannot be used by this code, or None when ``found`` is :data:`FEATURE_LAYOUT_VERSION`."""
    if found == FEATURE_LAYOUT_VERSION:
        return None
    return f"{what} of feature layout v{found}; this code uses v{FEATURE_LAYOUT_VERSION}"


def check_layout_version(found: object, what: str, error: type[Exception] = ValueError, hint: str = "") -> None:
    """Raise ``error`` (the caller's error type: StoreError, TrainingError...) with
    :func:`layout_version_problem` and ``hint`` appended, when ``found`` is not this layout."""
    problem = layout_version_problem(found, what)
    if problem:
        raise error(problem + hint)
STEP_SECONDS = 1.0 / CONTROLLER_FPS
#: Paper: a foot joint is in contact below 5 cm; the authors' code adds 0.5 up to 10 cm.
CONTACT_HEIGHT = 0.05
CONTACT_SOFT_HEIGHT = 0.10

_L_HIP, _R_HIP = BODY_JOINT_NAMES.index("left_hip"), BODY_JOINT_NAMES.index("right_hip")
_L_SHOULDER, _R_SHOULDER = BODY_JOINT_NAMES.index("left_shoulder"), BODY_JOINT_NAMES.index("right_shoulder")


@dataclass(frozen=True)
class Field:
    name: str
    width: int
    units: str
    frame: str
    doc: str


class Layout:
    """Named, contiguous slices of a feature vector."""

    def __init__(self, *fields: Field) -> None:
        self.fields = fields
        self.slices: dict[str, slice] = {}
        start = 0
        for f in fields:
            self.slices[f.name] = slice(start, start + f.width)
            start += f.width
        self.width = start

    def __getitem__(self, name: str) -> slice:
        return self.slices[name]

    def split(self, vector: torch.Tensor) -> dict[str, torch.Tensor]:
        return {name: vector[..., s] for name, s in self.slices.items()}

    def join(self, parts: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat([parts[f.name] for f in self.fields], dim=-1)


STATE_LAYOUT = Layout(
    Field("root_position", 3, "m", "canonical", "pelvis position (x right, y forward, z height above the floor)"),
    Field("joint_positions", 63, "m", "canonical", "joints 1-21, [21, 3]"),
    Field("root_rotation", 6, "6D", "canonical", "pelvis orientation"),
    Field("joint_rotations", 126, "6D", "parent-local", "joints 1-21 local rotations, [21, 6]"),
    Field("joint_velocities", 66, "m/s", "canonical", "all 22 joints, displacement since the previous step / 0.1 s"),
    Field("root_angular_velocity", 1, "rad/s", "-", "heading change since the previous step / 0.1 s"),
    Field("foot_contacts", 4, "0..1", "-", "left/right ankle, left/right foot: 1 below 5 cm (0.5 below 10 cm in soft mode)"),
)
HISTORY_LAYOUT = Layout(
    Field("past_positions", 15, "m", "canonical", "root, wrists, feet at the previous step, [5, 3]"),
    Field("past_root_rotation", 6, "6D", "canonical", "pelvis orientation at the previous step"),
    Field("past_velocities", 15, "m/s", "canonical", "velocities of root, wrists, feet at the previous step, [5, 3]"),
    Field("past_root_angular_velocity", 1, "rad/s", "-", "heading rate at the previous step"),
)
TARGET_LAYOUT = Layout(
    Field("next_state", STATE_LAYOUT.width, "(state)", "canonical of this step", "pose state of the next step"),
    Field("future_positions", 15, "m", "canonical of the next step", "root, wrists, feet two steps ahead, [5, 3]"),
)
GOAL_PARTS = len(GOAL_JOINTS)  # root, left wrist, right wrist, left foot, right foot
GOAL_WIDTH = 3 * GOAL_PARTS


def _t(a) -> torch.Tensor:
    return a if isinstance(a, torch.Tensor) else torch.as_tensor(np.asarray(a), dtype=torch.float64)


def heading_of(joints: torch.Tensor) -> torch.Tensor:
    """``[..., 22, 3]`` world joints -> ``[...]`` heading (rad): angle of forward from +x."""
    right = (joints[..., _R_HIP, :2] - joints[..., _L_HIP, :2]) + (joints[..., _R_SHOULDER, :2] - joints[..., _L_SHOULDER, :2])
    forward_x, forward_y = -right[..., 1], right[..., 0]  # right turned +90 degrees
    return torch.atan2(forward_y, forward_x)


def world_from_canonical(heading: torch.Tensor) -> torch.Tensor:
    """``[...]`` heading -> ``[..., 3, 3]`` rotation taking canonical axes to world (+y -> forward)."""
    return rotation_z(heading - torch.pi / 2)


def to_canonical(points: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """World points ``[..., P, 3]`` -> canonical ``[..., P, 3]`` of frames ``origin [..., 3]``, ``heading [...]``."""
    rot = world_from_canonical(heading)  # [..., 3, 3]
    return torch.einsum("...ba,...pb->...pa", rot, points - origin[..., None, :])


def to_world(points: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_canonical`."""
    rot = world_from_canonical(heading)
    return torch.einsum("...ab,...pb->...pa", rot, points) + origin[..., None, :]


def frame_of(joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Canonical frame ``(origin [..., 3], heading [...])`` of world joints ``[..., 22, 3]``."""
    origin = torch.zeros_like(joints[..., 0, :])
    origin[..., :2] = joints[..., 0, :2]
    return origin, heading_of(joints)


def contacts(joint_heights: torch.Tensor, rest_heights: torch.Tensor, soft: bool = False) -> torch.Tensor:
    """Foot contacts from heights above the floor ``[..., 4]`` minus the joints' rest heights
    above the sole ``[4]`` (so that 0 means "as low as standing on the floor")."""
    height = joint_heights - rest_heights
    hard = (height < CONTACT_HEIGHT).to(joint_heights.dtype)
    if not soft:
        return hard
    return torch.where(height < CONTACT_SOFT_HEIGHT, torch.clamp(hard + 0.5, max=1.0), torch.zeros_like(hard))


def pose_state(joints: torch.Tensor, prev_joints: torch.Tensor, poses: torch.Tensor, heading: torch.Tensor,
               prev_heading: torch.Tensor, origin: torch.Tensor, frame_heading: torch.Tensor,
               foot_rest: torch.Tensor, soft_contacts: bool = False) -> torch.Tensor:
    """State vector ``[..., 269]`` of a pose seen from the frame ``(origin, frame_heading)``.

    joints, prev_joints: ``[..., 22, 3]`` world joints of this and the previous step;
    poses: ``[..., 52, 3]`` axis-angle of this step; heading, prev_heading: ``[...]`` their
    canonical headings; foot_rest: ``[4]`` rest heights of the foot joints above the sole.
    """
    local = to_canonical(joints, origin, frame_heading)  # [..., 22, 3]
    velocity = to_canonical(joints - prev_joints, torch.zeros_like(origin), frame_heading) / STEP_SECONDS
    rot = world_from_canonical(frame_heading)
    root = torch.swapaxes(rot, -1, -2) @ axis_angle_to_matrix(poses[..., 0, :])
    parts = {
        "root_position": local[..., 0, :],
        "joint_positions": local[..., 1:, :].flatten(-2),
        "root_rotation": matrix_to_rot6d(root),
        "joint_rotations": matrix_to_rot6d(axis_angle_to_matrix(poses[..., 1:22, :])).flatten(-2),
        "joint_velocities": velocity.flatten(-2),
        "root_angular_velocity": (wrap_angle(heading - prev_heading) / STEP_SECONDS)[..., None],
        "foot_contacts": contacts(joints[..., list(FOOT_JOINTS), 2], foot_rest, soft_contacts),
    }
    return STATE_LAYOUT.join(parts)


def run_features(joints, poses, foot_rest, soft_contacts: bool = False) -> dict[str, torch.Tensor]:
    """Features of every valid step of one 10 FPS run.

    joints ``[..., N, 22, 3]`` world metres, poses ``[..., N, 52, 3]`` axis-angle, foot_rest
    ``[4]`` metres. Valid steps are ``n = 2 .. N-3`` (history needs two steps back, targets two
    ahead), so every output has ``N - 4`` rows along the run axis:
    ``x [.., N-4, 269]``, ``h [.., N-4, 37]``, ``y [.., N-4, 284]``, ``goal_world [.., N-4, 5, 3]``,
    ``frame [.., N-4, 4]`` (origin x, origin y, heading, root height), ``step [N-4]`` (= n).
    """
    joints, poses, foot_rest = _t(joints), _t(poses), _t(foot_rest).to(_t(joints).dtype)
    count = joints.shape[-3]
    if count < 5:
        raise ValueError(f"a run needs at least 5 steps for one window, got {count}")
    origin, heading = frame_of(joints)  # [..., N, 3], [..., N]
    n = torch.arange(2, count - 2)

    def rows(a: torch.Tensor, k: int, dims: int) -> torch.Tensor:
        return a.index_select(a.ndim - dims - 1, n + k)

    j = lambda k: rows(joints, k, 2)  # noqa: E731
    p = lambda k: rows(poses, k, 2)  # noqa: E731
    o = lambda k: rows(origin, k, 1)  # noqa: E731
    hd = lambda k: rows(heading, k, 0)  # noqa: E731
    goal = list(GOAL_JOINTS)
    x = pose_state(j(0), j(-1), p(0), hd(0), hd(-1), o(0), hd(0), foot_rest, soft_contacts)
    past_vel = to_canonical(j(-1)[..., goal, :] - j(-2)[..., goal, :], torch.zeros_like(o(0)), hd(0)) / STEP_SECONDS
    past_root = torch.swapaxes(world_from_canonical(hd(0)), -1, -2) @ axis_angle_to_matrix(p(-1)[..., 0, :])
    h = HISTORY_LAYOUT.join({
        "past_positions": to_canonical(j(-1)[..., goal, :], o(0), hd(0)).flatten(-2),
        "past_root_rotation": matrix_to_rot6d(past_root),
        "past_velocities": past_vel.flatten(-2),
        "past_root_angular_velocity": (wrap_angle(hd(-1) - rows(heading, -2, 0)) / STEP_SECONDS)[..., None],
    })
    y = TARGET_LAYOUT.join({
        "next_state": pose_state(j(1), j(0), p(1), hd(1), hd(0), o(0), hd(0), foot_rest, soft_contacts),
        "future_positions": to_canonical(j(2)[..., goal, :], o(1), hd(1)).flatten(-2),
    })
    frame = make_frame(o(0), hd(0), j(0)[..., 0, 2])
    return {"x": x, "h": h, "y": y, "goal_world": j(0)[..., goal, :], "frame": frame, "step": n}


def run_features_np(joints: np.ndarray, poses: np.ndarray, foot_rest: np.ndarray,
                    soft_contacts: bool = False) -> dict[str, np.ndarray]:
    """:func:`run_features` on numpy arrays (float64 inside, float32 out)."""
    out = run_features(np.asarray(joints, np.float64), np.asarray(poses, np.float64),
                       np.asarray(foot_rest, np.float64), soft_contacts)
    return {k: (v.numpy().astype(np.float32) if k != "step" else v.numpy()) for k, v in out.items()}


#: A canonical frame as windows store it, ``[..., FRAME_WIDTH]``: the world origin's x and y (m,
#: the root's floor point), the heading (rad about +z) and the root's height (m).
FRAME_COLUMNS = ("origin_x", "origin_y", "heading", "root_z")
FRAME_WIDTH = len(FRAME_COLUMNS)
_OX, _OY, _HEADING, _ROOT_Z = range(FRAME_WIDTH)


def make_frame(origin: torch.Tensor, heading: torch.Tensor, root_z: torch.Tensor) -> torch.Tensor:
    """``[..., FRAME_WIDTH]`` from a world origin ``[..., 2+]`` (m; z ignored), heading ``[...]`` (rad)
    and root height ``[...]`` (m)."""
    return torch.stack([origin[..., 0], origin[..., 1], heading, root_z], dim=-1)


def frame_heading(frame: torch.Tensor) -> torch.Tensor:
    """Heading ``[...]`` (rad) of frames ``[..., FRAME_WIDTH]``."""
    return frame[..., _HEADING]


def frame_origin(frame: torch.Tensor) -> torch.Tensor:
    """World origin ``[..., 3]`` (m, on the floor: z = 0) of frames ``[..., FRAME_WIDTH]``."""
    return torch.stack([frame[..., _OX], frame[..., _OY], torch.zeros_like(frame[..., _OX])], dim=-1)


def frame_root(frame: torch.Tensor) -> torch.Tensor:
    """World root position ``[..., 3]`` (m) of frames ``[..., FRAME_WIDTH]``: the origin at the root's height."""
    return torch.stack([frame[..., _OX], frame[..., _OY], frame[..., _ROOT_Z]], dim=-1)


def goal_targets(goal_world: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """Goal joints ``[..., 5, 3]`` (world) in the canonical frame ``[..., FRAME_WIDTH]`` -> ``[..., 15]``."""
    return to_canonical(goal_world, frame_origin(frame), frame_heading(frame)).flatten(-2)


def feature_table() -> str:
    """Every feature's slice, units and frame as a Markdown table (README)."""
    rows = ["| vector | slice | feature | units | frame | meaning |", "|---|---|---|---|---|---|"]
    for vector, layout in (("x", STATE_LAYOUT), ("h", HISTORY_LAYOUT), ("y", TARGET_LAYOUT)):
        for f in layout.fields:
            s = layout[f.name]
            rows.append(f"| {vector} [{layout.width}] | {s.start}:{s.stop} | {f.name} | {f.units} | {f.frame} | {f.doc} |")
    rows.append(f"| goal [{GOAL_WIDTH}] | 0:15 | goal_positions | m | canonical | root, left/right wrist, left/right foot of a future step |")
    return "\n".join(rows)


# --- mirror augmentation in the canonical frame (x -> -x, left <-> right) --------------------

def _mirror_points(flat: torch.Tensor, joints: list[int] | None) -> torch.Tensor:
    points = flat.unflatten(-1, (-1, 3)).clone()
    points[..., 0] = -points[..., 0]
    return points[..., joints, :].flatten(-2) if joints is not None else points.flatten(-2)


def _mirror_rot6d(flat: torch.Tensor, joints: list[int] | None) -> torch.Tensor:
    # R -> M R M with M = diag(-1, 1, 1): in 6D (two columns c0, c1): c0 -> -M c0... written out:
    # (M R M)[:, k] = M R[:, k] * (-1 if k == 0 else 1)
    rot = flat.unflatten(-1, (-1, 2, 3)).clone()  # [..., J, column, row]
    rot[..., 0] = -rot[..., 0]  # M on the rows
    rot[..., 0, :] = -rot[..., 0, :]  # and on the first column
    return rot[..., joints, :, :].flatten(-3) if joints is not None else rot.flatten(-3)


def _subset_swap(joints: tuple[int, ...]) -> list[int]:
    """Left/right partners within a subset of body joints, as positions in ``joints`` (from the one
    mirror permutation, :data:`~mob_builder.conventions.BODY_MIRROR_PERMUTATION`)."""
    return [joints.index(BODY_MIRROR_PERMUTATION[j]) for j in joints]


_BODY_SWAP = list(BODY_MIRROR_PERMUTATION)
_GOAL_SWAP = _subset_swap(tuple(GOAL_JOINTS))
_FOOT_SWAP = _subset_swap(tuple(FOOT_JOINTS))


def mirror_state(x: torch.Tensor) -> torch.Tensor:
    """The state ``[..., 269]`` of the mirrored pose (reflect canonical x, swap left and right)."""
    p = STATE_LAYOUT.split(x)
    nonroot = [j - 1 for j in _BODY_SWAP[1:]]
    return STATE_LAYOUT.join({
        "root_position": _mirror_points(p["root_position"], None),
        "joint_positions": _mirror_points(p["joint_positions"], nonroot),
        "root_rotation": _mirror_rot6d(p["root_rotation"], None),
        "joint_rotations": _mirror_rot6d(p["joint_rotations"], nonroot),
        "joint_velocities": _mirror_points(p["joint_velocities"], _BODY_SWAP),
        "root_angular_velocity": -p["root_angular_velocity"],
        "foot_contacts": p["foot_contacts"][..., _FOOT_SWAP],
    })


def mirror_history(h: torch.Tensor) -> torch.Tensor:
    p = HISTORY_LAYOUT.split(h)
    return HISTORY_LAYOUT.join({
        "past_positions": _mirror_points(p["past_positions"], _GOAL_SWAP),
        "past_root_rotation": _mirror_rot6d(p["past_root_rotation"], None),
        "past_velocities": _mirror_points(p["past_velocities"], _GOAL_SWAP),
        "past_root_angular_velocity": -p["past_root_angular_velocity"],
    })


def mirror_target(y: torch.Tensor) -> torch.Tensor:
    p = TARGET_LAYOUT.split(y)
    return TARGET_LAYOUT.join({"next_state": mirror_state(p["next_state"]),
                               "future_positions": _mirror_points(p["future_positions"], _GOAL_SWAP)})


# --- auto-regressive step: a predicted target becomes the next state (rollouts, inference) --

def _frame_parts(frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return frame_origin(frame), frame_heading(frame)


def _rotate_vectors(flat: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """Rotate ``[..., P*3]`` vectors by ``[..., 3, 3]``."""
    return torch.einsum("...ab,...pb->...pa", rotation, flat.unflatten(-1, (-1, 3))).flatten(-2)


def frame_to_world(points: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """Points ``[..., P, 3]`` in the canonical frames ``frame [..., 4]`` -> world ``[..., P, 3]``."""
    origin, heading = _frame_parts(frame.to(points.dtype))
    return to_world(points, origin, heading)


def state_joints(x: torch.Tensor) -> torch.Tensor:
    """Joints ``[..., 22, 3]`` (m, root first, :data:`BODY_JOINT_NAMES` order) of a state ``x [..., 269]``,
    in the state's own canonical frame."""
    p = STATE_LAYOUT.split(x)
    return torch.cat([p["root_position"][..., None, :], p["joint_positions"].unflatten(-1, (21, 3))], dim=-2)


def state_world_joints(x: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """World joints ``[..., 22, 3]`` of a state ``x [..., 269]`` seen from ``frame [..., 4]``."""
    return frame_to_world(state_joints(x), frame)


def reframe_state(x: torch.Tensor, frame: torch.Tensor, new_frame: torch.Tensor) -> torch.Tensor:
    """A state ``x [..., 269]`` seen from ``frame [..., 4]``, re-expressed in ``new_frame``.

    Positions move with the frames, orientations and velocities turn with them; joint
    rotations, the heading rate and contacts do not depend on the frame.
    """
    origin, heading = _frame_parts(new_frame)
    relative = torch.swapaxes(world_from_canonical(heading), -1, -2) @ world_from_canonical(frame_heading(frame))
    p = STATE_LAYOUT.split(x)
    local = to_canonical(state_world_joints(x, frame), origin, heading)
    return STATE_LAYOUT.join({
        "root_position": local[..., 0, :],
        "joint_positions": local[..., 1:, :].flatten(-2),
        "root_rotation": matrix_to_rot6d(relative @ rot6d_to_matrix(p["root_rotation"])),
        "joint_rotations": p["joint_rotations"],
        "joint_velocities": _rotate_vectors(p["joint_velocities"], relative),
        "root_angular_velocity": p["root_angular_velocity"],
        "foot_contacts": p["foot_contacts"],
    })


#: values of :func:`advance`'s ``heading``: "integrate" (the predicted root angular velocity
#: turns the frame, as the authors integrate it) or "joints" (the canonical heading of the
#: predicted joints, the rule before)
HEADING_RULES = ("integrate", "joints")


def advance(x: torch.Tensor, y: torch.Tensor, frame: torch.Tensor, *, foot_rest: torch.Tensor | None = None,
            soft_contacts: bool | torch.Tensor = False, heading: str = "integrate") -> dict[str, torch.Tensor]:
    """Step ``n -> n + 1`` from a target ``y [..., 284]`` (prediction or ground truth): the one
    integration rule of training rollouts and inference.

    ``x [..., 269]`` is the state of step ``n`` and ``frame [..., 4]`` its canonical frame in
    the world. The next frame's origin is the predicted root's floor point; its heading is the
    current heading plus the predicted root angular velocity times 0.1 s (``heading="integrate"``,
    the authors' rule) or the canonical heading of the predicted joints (``"joints"``). The next
    state and history are re-expressed in it. With ``foot_rest`` (``[..., 4]`` or ``[4]`` m, the
    body's foot-joint rest heights, ``sequence/foot_rest_height``), the next state's foot contacts
    are recomputed from the predicted foot heights with the windows' rule (:func:`contacts`;
    ``soft_contacts`` bool or ``[...]`` bool: the store's ``contact_rule`` is "soft"); without it
    they are the predicted values. Returns ``x`` ``[..., 269]`` and ``h`` ``[..., 37]`` of step
    ``n + 1``, its ``frame`` ``[..., 4]`` and ``root`` ``[..., 3]`` (world pelvis, where canonical
    occupancy is sampled). Feeding ground-truth targets reproduces the stored windows of the
    next step (tested), under either heading rule.
    """
    if heading not in HEADING_RULES:
        raise ValueError(f"advance: heading must be one of {', '.join(HEADING_RULES)}, got {heading!r}")
    nxt = TARGET_LAYOUT.split(y)["next_state"]
    joints_next = state_world_joints(nxt, frame)  # [..., 22, 3]
    origin_next, heading_next = frame_of(joints_next)
    if heading == "integrate":
        turn = STATE_LAYOUT.split(nxt)["root_angular_velocity"][..., 0] * STEP_SECONDS
        heading_next = wrap_angle(frame_heading(frame).to(turn.dtype) + turn)
    frame_next = make_frame(origin_next, heading_next, joints_next[..., 0, 2])
    x_next = reframe_state(nxt, frame, frame_next)
    if foot_rest is not None:
        heights = joints_next[..., list(FOOT_JOINTS), 2]
        rest = foot_rest.to(heights.dtype)
        fed = contacts(heights, rest, soft=True) if soft_contacts is True else contacts(heights, rest)
        if isinstance(soft_contacts, torch.Tensor):
            fed = torch.where(soft_contacts[..., None], contacts(heights, rest, soft=True), fed)
        x_next = x_next.clone()
        x_next[..., STATE_LAYOUT["foot_contacts"]] = fed.to(x_next.dtype)
    # rotation taking vectors of frame n into frame n + 1
    relative = torch.swapaxes(world_from_canonical(heading_next), -1, -2) @ world_from_canonical(frame_heading(frame))
    p_now = STATE_LAYOUT.split(x)
    goal = list(GOAL_JOINTS)
    joints_now = state_world_joints(x, frame)
    velocity_now = p_now["joint_velocities"].unflatten(-1, (22, 3))[..., goal, :].flatten(-2)
    h_next = HISTORY_LAYOUT.join({
        "past_positions": to_canonical(joints_now[..., goal, :], origin_next, heading_next).flatten(-2),
        "past_root_rotation": matrix_to_rot6d(relative @ rot6d_to_matrix(p_now["root_rotation"])),
        "past_velocities": _rotate_vectors(velocity_now, relative),
        "past_root_angular_velocity": p_now["root_angular_velocity"],
    })
    return {"x": x_next, "h": h_next, "frame": frame_next, "root": joints_next[..., 0, :]}
