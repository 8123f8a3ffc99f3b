"""Start states of rollout agents (:class:`AgentStart`): standing, a MOB sequence frame, an AMASS frame.

A start is the body at the start step and at the two 10 FPS steps before it (the controller's
state holds velocities and its history the step before, :mod:`mob_builder.canonical.features`):
world joints ``[N, 22, 3]`` (m, SMPL body joint order) and SMPL body rotations ``[N, 22, 3]``
(axis-angle, root global in the z-up world, the rest parent-local). Its features are made by
:func:`mob_builder.canonical.features.run_features`, the function that made the training windows.

Bodies are the embedded mannequin (the store's default body): its neutral shape, its rest
pelvis ``J0`` for the SMPL-H translation convention (``trans = pelvis - J0``) and its foot
rest heights for contacts. Floors are at ``z = 0`` unless a start says otherwise.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mob_builder.canonical.features import make_frame, run_features
from mob_builder.conventions import (
    BODY_JOINT_NAMES,
    CONTROLLER_STRIDE,
    NUM_BODY_JOINTS,
    NUM_POSE_JOINTS,
    TARGET_FPS,
)
from mob_builder.errors import MobError
from mob_builder.rotations import axis_rotation, body_root_rotation, matrix_to_axis_angle, rotation_about_z

#: The default standing pose: arms lowered from the T-pose by this much, elbows bent (rad),
#: inside the range the demo corpus stands in (64-74 and 8-20 degrees).
STAND_ARM_LOWER = np.deg2rad(69.0)
STAND_ELBOW = np.deg2rad(14.0)
#: Longest AMASS file read for a start (seconds): posing it to find its floor is the cost.
MAX_START_SECONDS = 3600.0


class StartError(MobError, ValueError):
    """A start state cannot be made (bad shapes, NaN, unknown sequence or frame, unreadable file)."""


_FIELDS = ("joints", "poses", "prev_joints", "prev_poses", "earlier_joints", "earlier_poses", "foot_rest")


@dataclass
class AgentStart:
    """A batch of ``N`` start states (float64 CPU tensors).

    joints, prev_joints, earlier_joints: ``[N, 22, 3]`` world m at the start step and the two
    10 FPS steps before it; poses, prev_poses, earlier_poses: ``[N, 22, 3]`` axis-angle of the
    same steps; foot_rest ``[N, 4]`` m, rest heights of the ankle and foot joints above the sole.
    """

    joints: torch.Tensor
    poses: torch.Tensor
    prev_joints: torch.Tensor
    prev_poses: torch.Tensor
    earlier_joints: torch.Tensor
    earlier_poses: torch.Tensor
    foot_rest: torch.Tensor

    def __post_init__(self) -> None:
        for name in _FIELDS:
            value = getattr(self, name)
            setattr(self, name, torch.as_tensor(value if isinstance(value, torch.Tensor) else np.asarray(value),
                                                dtype=torch.float64).cpu())
        n = self.joints.shape[0] if self.joints.dim() == 3 else -1
        for name in _FIELDS:
            want = (n, 4) if name == "foot_rest" else (n, NUM_BODY_JOINTS, 3)
            if tuple(getattr(self, name).shape) != want:
                raise StartError(f"start {name} must be {list(want)}, got {list(getattr(self, name).shape)}")
            if not torch.isfinite(getattr(self, name)).all():
                raise StartError(f"start {name} holds NaN or infinite values")

    def __len__(self) -> int:
        return int(self.joints.shape[0])

    @classmethod
    def cat(cls, starts: list[AgentStart]) -> AgentStart:
        return cls(*(torch.cat([getattr(s, f) for s in starts]) for f in _FIELDS))

    def select(self, index) -> AgentStart:
        index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        return AgentStart(*(getattr(self, f)[index] for f in _FIELDS))

    def moved(self, angle: float, translation=(0.0, 0.0, 0.0)) -> AgentStart:
        """The same starts turned by ``angle`` (rad) about the world z axis through the origin, then
        translated by ``translation`` (m)."""
        rot = torch.as_tensor(rotation_about_z(angle), dtype=torch.float64)
        shift = torch.as_tensor(np.asarray(translation, dtype=np.float64))

        def points(p):
            return p @ rot.T + shift

        def roots(aa):
            out = aa.clone()
            out[:, 0] = torch.as_tensor(matrix_to_axis_angle(rot.numpy() @ _aa_matrix(aa[:, 0].numpy())))
            return out

        return AgentStart(points(self.joints), roots(self.poses), points(self.prev_joints), roots(self.prev_poses),
                          points(self.earlier_joints), roots(self.earlier_poses), self.foot_rest)

    def features(self, soft_contacts: bool = False) -> dict[str, torch.Tensor]:
        """``x [N, 269]``, ``h [N, 37]``, ``frame [N, 4]`` (float64) of the start step, from
        :func:`run_features` over the run ``earlier, prev, start, start, start`` (the two
        repeated steps only feed the targets, which are not used); contacts by the soft rule if asked."""
        joints = torch.stack([self.earlier_joints, self.prev_joints, self.joints, self.joints, self.joints], dim=1)
        poses = torch.zeros(len(self), 5, NUM_POSE_JOINTS, 3, dtype=torch.float64)
        poses[:, :, :NUM_BODY_JOINTS] = torch.stack([self.earlier_poses, self.prev_poses, self.poses, self.poses,
                                                     self.poses], dim=1)
        f = run_features(joints, poses, self.foot_rest[:, None, :], soft_contacts)
        return {"x": f["x"][:, 0], "h": f["h"][:, 0], "frame": f["frame"][:, 0]}


def _aa_matrix(aa: np.ndarray) -> np.ndarray:
    from mob_builder.rotations import axis_angle_to_matrix

    return axis_angle_to_matrix(aa)


# --- the body -----------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def mannequin():
    """The embedded mannequin body (built once, about 0.6 s)."""
    from mob_builder.body import load_body_model

    return load_body_model("mannequin")


def rest_pelvis() -> np.ndarray:
    """``J0 [3]`` of the mannequin: ``trans = pelvis - J0`` (SMPL-H translation convention)."""
    return np.asarray(mannequin().rest_pelvis(None), dtype=np.float64)


@functools.lru_cache(maxsize=1)
def _standing() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(joints [22, 3], poses [22, 3], foot_rest [4])`` of the mannequin standing on ``z = 0``,
    pelvis above the origin, facing +x (heading 0)."""
    from mob_builder.motion import MotionSequence
    from mob_builder.process import foot_rest_heights

    rot = np.tile(np.eye(3), (NUM_POSE_JOINTS, 1, 1))
    rot[0] = body_root_rotation(0.0)
    index = {name: i for i, name in enumerate(BODY_JOINT_NAMES)}
    rot[index["left_shoulder"]] = axis_rotation("z", -STAND_ARM_LOWER)
    rot[index["right_shoulder"]] = axis_rotation("z", STAND_ARM_LOWER)
    rot[index["left_elbow"]] = axis_rotation("y", -STAND_ELBOW)
    rot[index["right_elbow"]] = axis_rotation("y", STAND_ELBOW)
    poses = np.repeat(matrix_to_axis_angle(rot)[None], 2, axis=0).astype(np.float32)  # [2, 52, 3]
    seq = MotionSequence(poses=poses, trans=np.zeros((2, 3), np.float32), betas=np.zeros(0), gender="neutral",
                         fps=TARGET_FPS, family="smplh", source="standing pose")
    body = mannequin()
    posed = body.pose(seq, 0, 1)
    joints = posed.joints[0].astype(np.float64)
    shift = np.array([-joints[0, 0], -joints[0, 1], -float(posed.vertices[0, :, 2].min())])
    return joints + shift, poses[0, :NUM_BODY_JOINTS].astype(np.float64), foot_rest_heights(body, seq).astype(np.float64)


def standing_start(position, heading=0.0) -> AgentStart:
    """Agents standing still: ``position [N, 3]`` or ``[3]`` m is the floor point under the pelvis
    (z = the floor's height), ``heading [N]`` or a float (rad, the facing direction's angle from +x)."""
    position = np.asarray(position, dtype=np.float64)
    if position.ndim == 1:
        position = position[None]
    if position.ndim != 2 or position.shape[1] != 3:
        raise StartError(f"standing_start: position must be [3] or [N, 3], got {list(position.shape)}")
    heading = np.broadcast_to(np.asarray(heading, dtype=np.float64).reshape(-1), (position.shape[0],)) \
        if np.size(heading) in (1, position.shape[0]) else None
    if heading is None:
        raise StartError(f"standing_start: heading must be a float or [N], got {np.shape(heading)} for N = "
                         f"{position.shape[0]}")
    if not (np.isfinite(position).all() and np.isfinite(heading).all()):
        raise StartError("standing_start: position or heading holds NaN or infinite values")
    joints0, poses0, foot_rest = _standing()
    rot = rotation_about_z(heading)  # [N, 3, 3]
    joints = np.einsum("nab,jb->nja", rot, joints0) + position[:, None, :]
    poses = np.repeat(poses0[None], len(position), axis=0)
    poses[:, 0] = matrix_to_axis_angle(rot @ _aa_matrix(poses0[0]))
    rest = np.repeat(foot_rest[None], len(position), axis=0)
    return AgentStart(joints, poses, joints, poses, joints, poses, rest)


def _three_steps(count: int, frame: int, what: str) -> list[int]:
    if not 0 <= frame < count:
        raise StartError(f"{what}: frame {frame} is outside its {count} frames")
    return [max(frame - 2 * CONTROLLER_STRIDE, 0), max(frame - CONTROLLER_STRIDE, 0), frame]


def start_from_sequence(store, sequence_id: str, frame: int = 0) -> AgentStart:
    """One agent at 30 FPS frame ``frame`` of MOB sequence ``sequence_id`` of ``store`` (a path or
    ``MobStore``), in the sequence's own world (its scene: ``StaticScene.from_store``). The steps
    before it are frames ``frame - 3`` and ``frame - 6`` (clamped at 0: a start at frame 0 is still)."""
    from mob_builder.store.reader import MobStore

    try:
        if not isinstance(store, MobStore):
            store = MobStore(str(store))
        shard, row = store.find(sequence_id)
        seq = store.read(shard, row)
    except MobError as exc:
        raise StartError(str(exc)) from None
    rows = _three_steps(seq.joints.shape[0], int(frame), f"{store.path}: sequence {sequence_id!r}")
    joints = seq.joints[rows].astype(np.float64)
    poses = seq.poses[rows, :NUM_BODY_JOINTS].astype(np.float64)
    rest = np.asarray(seq.row["foot_rest_height"], dtype=np.float64).reshape(1, 4)
    return AgentStart(joints[2:3], poses[2:3], joints[1:2], poses[1:2], joints[0:1], poses[0:1], rest)


def start_from_amass(npz_path, frame: int = 0) -> AgentStart:
    """One agent at frame ``frame`` (at 30 FPS, after resampling) of an AMASS npz, posed on the
    mannequin (its neutral shape; the file's betas are not used), the floor at the lowest vertex of
    the whole sequence (as MOB stores set it) and x, y as in the file."""
    from mob_builder.body.base import pose_chunks
    from mob_builder.corpora.amass import AmassAdapter
    from mob_builder.process import check_length, foot_rest_heights
    from mob_builder.resample import resample

    path = Path(npz_path)
    if not path.is_file():
        raise StartError(f"{path}: no such AMASS file")
    try:
        (seq,) = AmassAdapter().read(path, path.parent)
        check_length(seq, MAX_START_SECONDS)
        seq = resample(seq, TARGET_FPS)
    except MobError as exc:
        raise StartError(str(exc)) from None
    rows = _three_steps(seq.num_frames, int(frame), str(path))
    body = mannequin()
    floor = min(float(p.vertices[..., 2].min()) for _, p in pose_chunks(body, seq))
    part = seq.replace(poses=seq.poses[rows], trans=seq.trans[rows])
    joints = body.pose(part, 0, 3).joints.astype(np.float64)
    joints[..., 2] -= floor
    poses = part.poses[:, :NUM_BODY_JOINTS].astype(np.float64)
    rest = foot_rest_heights(body, seq).astype(np.float64).reshape(1, 4)
    return AgentStart(joints[2:3], poses[2:3], joints[1:2], poses[1:2], joints[0:1], poses[0:1], rest)


def start_frame(start: AgentStart) -> torch.Tensor:
    """Canonical frames ``[N, 4]`` of the start steps (cheap: no features)."""
    from mob_builder.canonical.features import frame_of

    origin, heading = frame_of(start.joints)
    return make_frame(origin, heading, start.joints[:, 0, 2])
