"""The rollout engine: a trained controller driving ``N`` agents at once through their scenes.

Each 10 FPS :meth:`RolloutEngine.step`, for all live agents together (tensors over the batch,
no Python loop over agents; loops run only over the distinct scenes of the batch):

1. canonical occupancy at the agent's state from ``scene.occupancy_at(t)``
   (:func:`~mob_builder.canonical.occupancy.canonical_occupancy`, the function of the windows);
2. the goal in the agent's canonical frame (:func:`~mob_builder.canonical.features.goal_targets`);
3. :meth:`Controller.predict <hoi_controller.model.Controller.predict>` with Gaussian noise
   (``noise_scale``; 0 = the mean motion) and field regulation on the scene volumes;
4. :func:`~mob_builder.canonical.features.advance`: the predicted next state moves the agent
   (root velocity and heading) and becomes its state and history, its foot contacts recomputed
   with the body's foot rest heights and the policy's contact rule, as in training;
5. goals: reached (mean distance of the goal's joints under its radius) -> the next waypoint,
   or hold in place (the agent idles until it is given another goal); time limits.

Each of canonical occupancy, the prediction and :func:`advance` is called from ONE place
(:meth:`RolloutEngine._occupancy`, :meth:`RolloutEngine._predict`, :meth:`RolloutEngine.step`),
exactly as training's rollouts call them (:func:`hoi_controller.train.rollout_losses`), so a
change to any of them reaches inference. Static scenes' prepared volumes (padded dense form,
coarsened field volumes, prefix sums) live on the scene's ``SceneVolumes`` and are reused by
every step; a dynamic scene is sampled at each agent's time every step.

Agents live in slots and come and go between steps (:meth:`add_agents`, :meth:`remove_agents`);
ids are never reused. Deterministic for a seed and the same sequence of calls.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from hoi_controller.goals import GOAL_RADIUS, GoalError, SitTarget, check_targets, load_sit_target
from hoi_controller.policy import Policy, load_policy
from hoi_controller.starts import (
    AgentStart,
    StartError,
    _standing,
    rest_pelvis,
    standing_start,
    start_from_amass,
    start_from_sequence,
)
from hoi_controller.trajectory import StepResult, Trajectory
from mob_builder.canonical.features import (
    STATE_LAYOUT,
    advance,
    frame_heading,
    frame_root,
    goal_targets,
    state_world_joints,
    world_from_canonical,
)
from mob_builder.canonical.geometry import matrix_to_axis_angle, rot6d_to_matrix
from mob_builder.canonical.occupancy import CELL_SIZE, canonical_occupancy
from mob_builder.canonical.volumes import SceneVolumes
from mob_builder.conventions import BODY_JOINT_NAMES, BODY_PARENTS, CONTROLLER_FPS, GOAL_JOINTS
from mob_builder.errors import MobError
from mob_builder.scene import Scene

__all__ = ["AgentStart", "RolloutEngine", "RolloutError", "StepResult", "Trajectory", "standing_start",
           "start_from_amass", "start_from_sequence", "load_policy", "Policy", "SitTarget", "load_sit_target",
           "body_points", "STEP_SECONDS"]

STEP_SECONDS = 1.0 / CONTROLLER_FPS
#: Joints checked for a start inside solid: pelvis, spine, neck and head (limbs may graze).
CORE_JOINTS = [BODY_JOINT_NAMES.index(n) for n in ("pelvis", "spine1", "spine2", "spine3", "neck", "head")]
#: Body points for penetration: samples per bone and the bone's radius (m) by its child joint;
#: the body is approximated by these tubes around the skeleton (a mannequin-sized body).
BONE_SAMPLES = 5
_TORSO = {"spine1", "spine2", "spine3", "neck", "left_hip", "right_hip"}
BONE_RADII = tuple(0.11 if n in _TORSO else 0.08 if n == "head" else 0.06 for n in BODY_JOINT_NAMES)


#: Agents per canonical-occupancy chunk: each holds ``(25 m + 1)^2`` column words and its 25^3
#: cells (about 0.25 MB at 4 cm; the point lookups before a volume's words exist go 32 agents at
#: a time, ``POINT_CHUNK``); fewer, larger chunks mean fewer small ops (CPU) or kernel launches.
OCCUPANCY_CHUNK = {"cpu": 256, "cuda": 512}


#: Most test points per canonical cell edge, ``ceil(CELL_SIZE / unit)``, the engine accepts: the
#: "intersect" rule tests ``(25 m + 1)^3`` points per agent per step, so a finer scene (under
#: 0.02 m voxels) would stall every agent sharing the engine.
MAX_LATTICE_FACTOR = 4


class RolloutError(MobError, ValueError):
    """A rollout call that cannot be done (unknown ids, bad goal or start, start inside solid...)."""


def body_points(joints: torch.Tensor) -> torch.Tensor:
    """Points ``[N, P, 3]`` (m) filling the body of world joints ``[N, 22, 3]`` approximately:
    :data:`BONE_SAMPLES` samples along each bone and, around each, six points at the bone's
    radius (:data:`BONE_RADII`) along the world axes."""
    child = torch.arange(1, len(BODY_PARENTS), device=joints.device)
    parent = torch.tensor(BODY_PARENTS[1:], device=joints.device)
    w = torch.linspace(0.0, 1.0, BONE_SAMPLES, device=joints.device, dtype=joints.dtype)
    a, b = joints[:, parent], joints[:, child]  # [N, 21, 3]
    samples = a[:, :, None] + (b - a)[:, :, None] * w[None, None, :, None]  # [N, 21, K, 3]
    radius = torch.tensor(BONE_RADII[1:], device=joints.device, dtype=joints.dtype)
    axes = torch.cat([torch.eye(3, device=joints.device, dtype=joints.dtype),
                      -torch.eye(3, device=joints.device, dtype=joints.dtype)])  # [6, 3]
    ring = radius[:, None, None] * axes[None]  # [21, 6, 3]
    points = samples[:, :, :, None] + ring[None, :, None]  # [N, 21, K, 6, 3]
    return torch.cat([samples.flatten(1, 2), points.flatten(1, 3)], dim=1)


def penetrated_voxels(volumes: SceneVolumes, volume_index: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """Distinct solid voxels ``[N]`` int64 of ``volumes`` holding the body points of ``joints [N, 22, 3]``
    (:func:`body_points`; outside a volume counts as solid, as in every lookup).

    The live count every step reports (``StepResult.penetration``, hoi-serve's frames): tubes
    around the skeleton, so no body mesh is posed per step. The paper's penetration metric is
    :func:`hoi_controller.metrics.body_penetration` over the posed mesh's vertices, which
    ``hoi-eval`` reports; the two count the same kind of thing but are not the same number."""
    flat = volumes.padded_flat(volume_index, body_points(joints))  # [N, P]
    rows, columns = volumes.solid[flat].nonzero(as_tuple=True)  # the few points in solid
    # a padded voxel's flat index is unique across the batch: (body, voxel) pairs as one key
    keys = rows * volumes.solid.numel() + flat[rows, columns]
    bodies = torch.unique(keys) // volumes.solid.numel()
    return torch.bincount(bodies, minlength=joints.shape[0])


def _concat(volumes: list[SceneVolumes]) -> SceneVolumes:
    """One SceneVolumes holding the single volumes of ``volumes`` in order: their packed forms
    concatenated when all have one, else their padded dense forms (dynamic scenes build only those)."""
    if len(volumes) == 1:
        return volumes[0]
    device = volumes[0].device
    fields = [torch.cat([getattr(v, f) for v in volumes]) for f in ("shapes", "origins", "units")]
    if all(v.bits is not None for v in volumes):
        sizes = [int(v.bits.numel()) for v in volumes]
        offsets = torch.tensor(np.concatenate([[0], np.cumsum(sizes)[:-1]]), dtype=torch.int64, device=device)
        return SceneVolumes(torch.cat([v.bits for v in volumes]), offsets, *fields)
    sizes = [int(v.solid.numel()) for v in volumes]
    starts = torch.tensor(np.concatenate([[0], np.cumsum(sizes)[:-1]]), dtype=torch.int64, device=device)
    return SceneVolumes._padded(torch.cat([v.solid for v in volumes]), starts, *fields)


class _Timer:
    """Seconds spent in the controller's network (forward hooks around ``Controller.forward``)."""

    def __init__(self, module: torch.nn.Module, device: torch.device) -> None:
        self.total, self.start, self.sync = 0.0, 0.0, device.type == "cuda"
        module.register_forward_pre_hook(self._before)
        module.register_forward_hook(self._after)

    def now(self) -> float:
        if self.sync:
            torch.cuda.synchronize()
        return time.perf_counter()

    def _before(self, module, args) -> None:
        self.start = self.now()

    def _after(self, module, args, output) -> None:
        self.total += self.now() - self.start


class RolloutEngine:
    """Batched rollouts of ``policy`` (see the module docstring).

    device: where to run (default the policy's; a different one gets its own copy of the
    controller); seed: of the noise generator; noise_scale: multiplies the N(0, 1) noise the
    network concatenates (0 = its mean motion); field_regulation: apply the field (when the
    policy's config enables it) on the agents' scenes.
    """

    def __init__(self, policy: Policy, device=None, seed: int = 0, noise_scale: float = 1.0,
                 field_regulation: bool = True, capacity: int = 8) -> None:
        import copy

        self.policy = policy
        self.device = torch.device(device) if device is not None else policy.device
        controller = policy.controller
        if self.device != policy.device:
            controller = copy.deepcopy(controller).to(self.device)
        self.controller = controller.eval()
        self.noise_dim = controller.config.noise_dim
        self.noise_scale = float(noise_scale)
        self.field_regulation = bool(field_regulation)
        self.generator = torch.Generator(device=self.device).manual_seed(int(seed))
        self.last_occupancy: torch.Tensor | None = None  # [n, 15625] of the last step's stepped agents
        self._timer = getattr(controller, "_rollout_timer", None)
        if self._timer is None:  # one pair of hooks per controller, however many engines share it
            self._timer = controller._rollout_timer = _Timer(controller, self.device)
        self._next_id = 0
        self._slot_of = np.zeros(0, dtype=np.int64)  # per id ever given: its slot, -1 once removed
        self._scenes: dict[int, Scene] = {}  # key -> scene (key = id(scene), kept alive here)
        self._combined: dict[tuple, SceneVolumes] = {}  # static scene combinations -> volumes
        standing = _standing()
        self.pelvis_height = float(standing[0][0, 2])
        self.j0 = torch.as_tensor(rest_pelvis(), dtype=torch.float32, device=self.device)
        self._allocate(max(1, capacity))

    # --- slots ---------------------------------------------------------------------------------

    def _allocate(self, capacity: int) -> None:
        d, f = self.device, torch.float32
        fresh = {
            "active": torch.zeros(capacity, dtype=torch.bool, device=d),
            "ids": torch.full((capacity,), -1, dtype=torch.int64, device=d),
            "x": torch.zeros(capacity, STATE_LAYOUT.width, dtype=f, device=d),
            "h": torch.zeros(capacity, 37, dtype=f, device=d),
            "frame": torch.zeros(capacity, 4, dtype=f, device=d),
            "t": torch.zeros(capacity, dtype=torch.float64, device=d),
            "time_limit": torch.full((capacity,), float("inf"), dtype=torch.float64, device=d),
            "joints": torch.zeros(capacity, 22, 3, dtype=f, device=d),
            "foot_rest": torch.zeros(capacity, 4, dtype=f, device=d),
            "poses": torch.zeros(capacity, 22, 3, dtype=f, device=d),
            "goal_world": torch.zeros(capacity, 5, 3, dtype=f, device=d),
            "goal_mask": torch.zeros(capacity, 5, dtype=torch.bool, device=d),
            "has_goal": torch.zeros(capacity, dtype=torch.bool, device=d),
            "radius": torch.full((capacity,), GOAL_RADIUS, dtype=f, device=d),
            "reached": torch.zeros(capacity, dtype=torch.bool, device=d),
            "done": torch.zeros(capacity, dtype=torch.bool, device=d),
            "distance": torch.zeros(capacity, dtype=f, device=d),
            "penetration": torch.zeros(capacity, dtype=torch.int64, device=d),
            "waypoints": torch.zeros(capacity, 1, 3, dtype=f, device=d),
            "wp_index": torch.zeros(capacity, dtype=torch.int64, device=d),
            "wp_count": torch.zeros(capacity, dtype=torch.int64, device=d),
        }
        old = getattr(self, "_slots", None)
        if old is not None:
            n = old["active"].shape[0]
            for key, value in old.items():
                if key == "waypoints" and value.shape[1] != fresh[key].shape[1]:
                    fresh[key] = torch.zeros(capacity, value.shape[1], 3, dtype=f, device=d)
                fresh[key][:n] = value
        self._slots = fresh
        scene = np.full(capacity, -1, dtype=np.int64)
        if old is not None:
            scene[:len(self._scene_of)] = self._scene_of
        self._scene_of = scene  # per slot: key of its scene in self._scenes (CPU: grouping)

    @property
    def ids(self) -> torch.Tensor:
        """Ids ``[N]`` of the live agents, in slot order."""
        s = self._slots
        return s["ids"][s["active"]]

    def __len__(self) -> int:
        return int(self._slots["active"].sum())

    @property
    def frames(self) -> torch.Tensor:
        """Canonical frames ``[N, 4]`` (origin x, y m, heading rad, root z m) of the live agents now,
        where the next step samples their occupancy."""
        s = self._slots
        return s["frame"][s["active"]].clone()

    def _rows(self, ids) -> torch.Tensor:
        """Slots of agent ``ids`` (RolloutError naming unknown ones)."""
        ids = np.asarray(ids.cpu() if isinstance(ids, torch.Tensor) else ids, dtype=np.int64).reshape(-1)
        known = (ids >= 0) & (ids < self._slot_of.size)
        rows = np.full(ids.shape, -1, dtype=np.int64)
        rows[known] = self._slot_of[ids[known]]
        if (rows < 0).any():
            raise RolloutError(f"unknown agent ids {ids[rows < 0].tolist()} (live: {self.ids.tolist()})")
        return torch.as_tensor(rows, device=self.device)

    def _register(self, scene: Scene) -> int:
        if not isinstance(scene, Scene):
            raise RolloutError(f"a scene must be a mob_builder.scene.Scene, got {type(scene).__name__}")
        unit = float(scene.unit)
        if not (unit > 0 and math.ceil(CELL_SIZE / unit - 1e-9) <= MAX_LATTICE_FACTOR):
            raise RolloutError(f"scene {scene.name or '(unnamed)'!r} has {unit:g} m voxels: finer than "
                               f"{CELL_SIZE / MAX_LATTICE_FACTOR:g} m costs the canonical occupancy more than "
                               f"{MAX_LATTICE_FACTOR} test points per cell edge; voxelize it coarser")
        key = id(scene)
        self._scenes[key] = scene
        return key

    def _forget_scenes(self) -> None:
        used = set(self._scene_of[self._slots["active"].cpu().numpy()].tolist())
        for key in list(self._scenes):
            if key not in used:
                del self._scenes[key]
        self._combined = {k: v for k, v in self._combined.items() if set(k) <= used}

    # --- agents --------------------------------------------------------------------------------

    def add_agents(self, start: AgentStart, scene: Scene, time_limit: float | None = None,
                   start_time: float = 0.0) -> torch.Tensor:
        """Add ``len(start)`` agents in ``scene``; returns their ids ``[n]``. Each starts at scene time
        ``start_time`` (s; agents joining a shared dynamic scene late pass its current time, so they
        see the door where the others see it), without a goal (it holds its place);
        ``time_limit`` (s): it is done that long after its start.

        Raises :class:`RolloutError` before adding any agent if a start's pelvis, spine or head
        lies in solid scene (or outside the scene's volume)."""
        if not isinstance(start, AgentStart):
            raise RolloutError(f"add_agents needs an AgentStart, got {type(start).__name__}")
        if time_limit is not None and not (np.isfinite(time_limit) and time_limit > 0):
            raise RolloutError(f"time_limit must be a positive number of seconds, got {time_limit}")
        if not (np.isfinite(start_time) and start_time >= 0):
            raise RolloutError(f"start_time must be a non-negative number of seconds, got {start_time}")
        key = self._register(scene)
        n = len(start)
        volumes = scene.occupancy_at(float(start_time), device=self.device)
        core = start.joints[:, CORE_JOINTS].to(self.device)
        inside = volumes.solid_at(torch.zeros(n, dtype=torch.int64, device=self.device), core)  # [n, 6]
        if bool(inside.any()):
            bad = inside.any(dim=1).nonzero().flatten().tolist()
            names = [BODY_JOINT_NAMES[CORE_JOINTS[j]] for j in inside[bad[0]].nonzero().flatten().tolist()]
            raise RolloutError(f"start {bad[:5]} lies inside solid scene {scene.name or '(unnamed)'!r} (or outside "
                               f"its volume): {', '.join(names)} of start {bad[0]} at "
                               f"{np.round(start.joints[bad[0], 0].numpy(), 3).tolist()} m")
        features = start.features(self.policy.soft_contacts)
        free = (~self._slots["active"]).nonzero().flatten()
        if free.numel() < n:
            capacity = self._slots["active"].shape[0]
            while capacity - int(self._slots["active"].sum()) < n:
                capacity *= 2
            self._allocate(capacity)
            free = (~self._slots["active"]).nonzero().flatten()
        rows = free[:n]
        s = self._slots
        ids = torch.arange(self._next_id, self._next_id + n, dtype=torch.int64, device=self.device)
        self._next_id += n
        self._slot_of = np.concatenate([self._slot_of, rows.cpu().numpy()])
        f = torch.float32
        s["active"][rows] = True
        s["ids"][rows] = ids
        s["x"][rows] = features["x"].to(self.device, f)
        s["h"][rows] = features["h"].to(self.device, f)
        s["frame"][rows] = features["frame"].to(self.device, f)
        s["t"][rows] = float(start_time)
        s["time_limit"][rows] = float("inf") if time_limit is None else float(start_time) + float(time_limit)
        s["joints"][rows] = start.joints.to(self.device, f)
        s["foot_rest"][rows] = start.foot_rest.to(self.device, f)
        s["poses"][rows] = start.poses.to(self.device, f)
        s["reached"][rows] = False
        s["done"][rows] = False
        s["penetration"][rows] = penetrated_voxels(volumes, torch.zeros(n, dtype=torch.int64, device=self.device),
                                                   s["joints"][rows])
        self._scene_of[rows.cpu().numpy()] = key
        self._hold(rows)
        return ids

    def remove_agents(self, ids) -> None:
        """Remove agents ``ids``; their slots are reused, their ids never."""
        rows = self._rows(ids)
        self._slot_of[self._slots["ids"][rows].cpu().numpy()] = -1
        self._slots["active"][rows] = False
        self._slots["ids"][rows] = -1
        self._scene_of[rows.cpu().numpy()] = -1
        self._forget_scenes()

    def set_scene(self, ids, scene: Scene) -> None:
        """Move agents ``ids`` into ``scene`` (from their next step on)."""
        rows = self._rows(ids)
        self._scene_of[rows.cpu().numpy()] = self._register(scene)
        self._forget_scenes()

    # --- goals ---------------------------------------------------------------------------------

    def _scene_bounds(self, rows: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners ``[n, 3]`` (m) of the scene volumes of ``rows`` (at their times)."""
        volumes, index = self._volumes(rows)
        lo = volumes.origins.cpu().numpy()
        hi = lo + volumes.shapes.cpu().numpy() * volumes.units.cpu().numpy()[:, None]
        index = index.cpu().numpy()
        return lo[index], hi[index]

    def set_goal(self, ids, targets, mask=None, radius: float = GOAL_RADIUS) -> None:
        """Give agents ``ids [n]`` the goal ``targets [n, 5, 3]`` (or ``[5, 3]`` for all), world m in
        GOAL_JOINTS order (root, left wrist, right wrist, left foot, right foot); ``mask [n, 5]``
        (or ``[5]``) True = joint given (default all). Reached within ``radius`` m (mean distance of
        the given joints). Any waypoint list of these agents is dropped."""
        rows = self._rows(ids)
        n = rows.numel()
        targets = np.asarray(targets, dtype=np.float64)
        if targets.ndim == 2:
            targets = np.broadcast_to(targets, (n, *targets.shape))
        mask = np.ones(targets.shape[:2], bool) if mask is None else np.asarray(mask, dtype=bool)
        if mask.ndim == 1:
            mask = np.broadcast_to(mask, (n, *mask.shape))
        try:
            check_targets(targets, mask, "set_goal")
        except GoalError as exc:
            raise RolloutError(str(exc)) from None
        if targets.shape[0] != n:
            raise RolloutError(f"set_goal: {targets.shape[0]} targets for {n} agents")
        if not (np.isfinite(radius) and radius > 0):
            raise RolloutError(f"set_goal: radius must be a positive number of metres, got {radius}")
        self._check_inside(rows, targets, mask, "set_goal")
        s = self._slots
        s["goal_world"][rows] = torch.as_tensor(np.where(mask[..., None], targets, 0.0), dtype=torch.float32,
                                                device=self.device)
        s["goal_mask"][rows] = torch.as_tensor(np.array(mask), device=self.device)
        s["has_goal"][rows] = torch.as_tensor(mask.any(axis=1), device=self.device)
        s["radius"][rows] = float(radius)
        s["reached"][rows] = False
        s["wp_count"][rows] = 0
        self._measure(rows)

    def _check_inside(self, rows: torch.Tensor, targets: np.ndarray, mask: np.ndarray, what: str) -> None:
        lo, hi = self._scene_bounds(rows)
        outside = ((targets < lo[:, None]) | (targets >= hi[:, None])).any(axis=2) & mask  # [n, 5]
        if outside.any():
            a, j = np.argwhere(outside)[0]
            raise RolloutError(f"{what}: goal of agent {int(self._slots['ids'][rows[a]])} ({GOAL_NAMES[j]} at "
                               f"{np.round(targets[a, j], 3).tolist()} m) is outside its scene "
                               f"({np.round(lo[a], 3).tolist()} .. {np.round(hi[a], 3).tolist()} m)")

    def set_waypoints(self, ids, points, radius: float = GOAL_RADIUS) -> None:
        """Walk agents ``ids`` (one id or many) through floor points ``points [W, 3]`` (m; z = the
        floor's height) in order: each is a root target at standing pelvis height; within
        ``radius`` m of one the next becomes the goal; the last one reached, the agent idles."""
        rows = self._rows(ids)
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 1:
            raise RolloutError(f"set_waypoints: points must be [W, 3] with W >= 1, got {list(points.shape)}")
        if not np.isfinite(points).all():
            raise RolloutError("set_waypoints: points hold NaN or infinite values")
        if not (np.isfinite(radius) and radius > 0):
            raise RolloutError(f"set_waypoints: radius must be a positive number of metres, got {radius}")
        roots = points + np.array([0.0, 0.0, self.pelvis_height])
        n, w = rows.numel(), points.shape[0]
        for k in range(w):  # each waypoint checked against every agent's scene
            self._check_inside(rows, np.broadcast_to(np.pad(roots[k][None], ((0, 4), (0, 0)))[None], (n, 5, 3)),
                               np.broadcast_to(np.eye(5, dtype=bool)[0], (n, 5)), f"set_waypoints (point {k})")
        s = self._slots
        if s["waypoints"].shape[1] < w:
            grown = torch.zeros(s["waypoints"].shape[0], w, 3, dtype=torch.float32, device=self.device)
            grown[:, :s["waypoints"].shape[1]] = s["waypoints"]
            s["waypoints"] = grown
        s["waypoints"][rows, :w] = torch.as_tensor(roots, dtype=torch.float32, device=self.device)
        s["wp_index"][rows] = 0
        s["wp_count"][rows] = w
        s["goal_world"][rows] = 0.0
        s["goal_world"][rows, 0] = s["waypoints"][rows, 0]
        s["goal_mask"][rows] = torch.tensor([True, False, False, False, False], device=self.device)
        s["has_goal"][rows] = True
        s["radius"][rows] = float(radius)
        s["reached"][rows] = False
        self._measure(rows)

    def set_sit(self, id, target: SitTarget | str, objects_dir=None, position=(0.0, 0.0, 0.0), yaw: float = 0.0,
                radius: float = GOAL_RADIUS) -> None:
        """Sit agent(s) ``id`` on ``target``: a :class:`SitTarget`, or a SAMP object YAML (path, or
        name among ``objects_dir``) placed at ``position`` turned by ``yaw`` (:func:`load_sit_target`)."""
        if not isinstance(target, SitTarget):
            try:
                target = load_sit_target(target, objects_dir, position, yaw)
            except GoalError as exc:
                raise RolloutError(str(exc)) from None
        foot = float(_standing()[2][2:].mean())  # the foot joints' rest height above the sole
        targets, mask = target.goal(foot)
        n = self._rows(id).numel()
        self.set_goal(id, np.broadcast_to(targets, (n, 5, 3)), np.broadcast_to(mask, (n, 5)), radius)

    def clear_goal(self, ids) -> None:
        """Agents ``ids`` drop their goal and idle in place."""
        self._hold(self._rows(ids))

    def _hold(self, rows: torch.Tensor) -> None:
        """Goal of ``rows``: stay where they are (every goal joint at its current place), not a goal to reach."""
        s = self._slots
        s["goal_world"][rows] = s["joints"][rows][:, list(GOAL_JOINTS)]
        s["goal_mask"][rows] = True
        s["has_goal"][rows] = False
        s["wp_count"][rows] = 0
        s["distance"][rows] = 0.0

    def _measure(self, rows: torch.Tensor) -> None:
        s = self._slots
        s["distance"][rows] = goal_distance(s["joints"][rows], s["goal_world"][rows], s["goal_mask"][rows])

    # --- stepping ------------------------------------------------------------------------------

    def _volumes(self, rows: torch.Tensor) -> tuple[SceneVolumes, torch.Tensor]:
        """The scene volumes of ``rows`` at their times and each row's volume index (one volume per
        static scene and per (dynamic scene, time)); static combinations are kept between steps."""
        keys = self._scene_of[rows.cpu().numpy()]
        scene_keys, scene_index = np.unique(keys, return_inverse=True)
        dynamic = np.array([self._scenes[int(k)].dynamic for k in scene_keys])
        if not dynamic.any():
            combo = tuple(int(k) for k in scene_keys)
            volumes = self._combined.get(combo)
            if volumes is None:
                volumes = self._combined[combo] = _concat([self._scenes[k].occupancy_at(0.0, device=self.device)
                                                           for k in combo])
            return volumes, torch.as_tensor(scene_index.reshape(-1), device=self.device)
        # dynamic scenes: one volume per (scene, time) pair; static ones keep time 0
        times = self._slots["t"][rows].cpu().numpy()
        times = np.where(dynamic[scene_index.reshape(-1)], np.round(times, 9), 0.0)
        pairs, index = np.unique(np.stack([scene_index.reshape(-1).astype(np.float64), times], axis=1), axis=0,
                                 return_inverse=True)
        parts = [self._scenes[int(scene_keys[int(k)])].occupancy_at(float(t), device=self.device) for k, t in pairs]
        return _concat(parts), torch.as_tensor(index.reshape(-1), device=self.device)

    def _occupancy(self, volumes: SceneVolumes, volume_index: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
        """Canonical occupancy ``[n, 15625]`` of agents in frames ``frame [n, 4]`` (one call per scene unit)."""
        units = volumes.units[volume_index]
        distinct = torch.unique(units)
        chunk = OCCUPANCY_CHUNK.get(self.device.type, 32)
        rule = self.controller.config.occupancy_rule  # the rule the policy was trained with
        if distinct.numel() == 1:
            return canonical_occupancy(volumes, volume_index, frame_root(frame), frame_heading(frame), chunk=chunk,
                                       rule=rule)
        out = torch.zeros(frame.shape[0], 25**3, dtype=torch.bool, device=self.device)
        for unit in distinct:
            rows = (units == unit).nonzero().flatten()
            out[rows] = canonical_occupancy(volumes, volume_index[rows], frame_root(frame[rows]),
                                            frame_heading(frame[rows]), chunk=chunk, rule=rule)
        return out

    def _predict(self, x, h, frame, goal_world, goal_mask, occupancy, volumes, volume_index) -> torch.Tensor:
        """Denormalised prediction ``y [n, 284]`` of one step (noise, field regulation)."""
        core = self.controller
        norm = core.normalizer
        n = x.shape[0]
        noise = torch.randn((n, self.noise_dim), generator=self.generator, device=self.device) * self.noise_scale
        given = torch.ones(n, dtype=torch.bool, device=self.device)
        prediction = core.predict(norm.normalise("x", x), norm.normalise("h", h), goal_targets(goal_world, frame),
                                  goal_mask, occupancy, given, noise=noise, frame=frame,
                                  volumes=volumes if self.field_regulation else None, volume_index=volume_index)
        return norm.denormalise("y", prediction.y)

    def _sync(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter()

    @torch.no_grad()
    def step(self) -> StepResult:
        """One 10 FPS step of every live agent that is not done (done agents keep their pose)."""
        s = self._slots
        tick = self._sync()
        run = (s["active"] & ~s["done"]).nonzero().flatten()
        timing = {"occupancy": 0.0, "network": 0.0, "field": 0.0, "other": 0.0}
        if run.numel():
            x, h, frame = s["x"][run], s["h"][run], s["frame"][run]
            volumes, volume_index = self._volumes(run)
            t0 = self._sync()
            occupancy = self._occupancy(volumes, volume_index, frame)
            self.last_occupancy = occupancy  # what the network saw this step, rows in slot order
            t1 = self._sync()
            self._timer.total = 0.0
            y = self._predict(x, h, frame, s["goal_world"][run], s["goal_mask"][run], occupancy, volumes,
                              volume_index)
            t2 = self._sync()
            timing["occupancy"] = t1 - t0
            timing["network"] = self._timer.total
            timing["field"] = max(t2 - t1 - self._timer.total, 0.0)
            nxt = advance(x, y, frame, foot_rest=s["foot_rest"][run], soft_contacts=self.policy.soft_contacts)
            s["x"][run], s["h"][run], s["frame"][run] = nxt["x"], nxt["h"], nxt["frame"]
            joints = state_world_joints(nxt["x"], nxt["frame"])
            s["joints"][run] = joints
            s["poses"][run] = state_poses(nxt["x"], nxt["frame"])
            s["t"][run] += STEP_SECONDS
            s["penetration"][run] = self._penetration(run, joints)
            self._goals(run)
            s["done"][run] = s["t"][run] >= s["time_limit"][run] - 1e-9
        live = s["active"].nonzero().flatten()
        trans = s["joints"][live, 0] - self.j0
        result = StepResult(ids=s["ids"][live].clone(), t=s["t"][live].clone(), joints=s["joints"][live].clone(),
                            poses=s["poses"][live].clone(), trans=trans, reached=s["reached"][live].clone(),
                            done=s["done"][live].clone(), goal_distance=s["distance"][live].clone(),
                            penetration=s["penetration"][live].clone(), goal_world=s["goal_world"][live].clone(),
                            goal_mask=s["goal_mask"][live].clone())
        timing["other"] = max(self._sync() - tick - timing["occupancy"] - timing["network"] - timing["field"], 0.0)
        result.timing = timing
        return result

    def _penetration(self, rows: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        volumes, volume_index = self._volumes(rows)  # the scenes at the agents' new times
        return penetrated_voxels(volumes, volume_index, joints)

    def _goals(self, rows: torch.Tensor) -> None:
        """Distances, waypoint advance and reaching (then holding in place) for ``rows`` after a step."""
        s = self._slots
        self._measure(rows)
        close = s["has_goal"][rows] & (s["distance"][rows] < s["radius"][rows])
        more = close & (s["wp_index"][rows] + 1 < s["wp_count"][rows])
        if bool(more.any()):
            moving = rows[more]
            s["wp_index"][moving] += 1
            s["goal_world"][moving, 0] = s["waypoints"][moving, s["wp_index"][moving]]
            self._measure(moving)
        reached = close & ~more
        if bool(reached.any()):
            done = rows[reached]
            s["reached"][done] = True
            distance = s["distance"][done].clone()
            self._hold(done)
            s["distance"][done] = distance

    def current(self) -> StepResult:
        """The live agents' state now, without stepping (timing empty)."""
        s = self._slots
        live = s["active"].nonzero().flatten()
        return StepResult(ids=s["ids"][live].clone(), t=s["t"][live].clone(), joints=s["joints"][live].clone(),
                          poses=s["poses"][live].clone(), trans=s["joints"][live, 0] - self.j0,
                          reached=s["reached"][live].clone(), done=s["done"][live].clone(),
                          goal_distance=s["distance"][live].clone(), penetration=s["penetration"][live].clone(),
                          goal_world=s["goal_world"][live].clone(), goal_mask=s["goal_mask"][live].clone())

    def run(self, seconds: float, progress: bool = True) -> Trajectory:
        """Step every live agent for ``seconds`` (10 steps a second); the trajectory holds the state
        before the first step and after each (``round(10 * seconds) + 1`` steps)."""
        from tqdm import tqdm

        if not (np.isfinite(seconds) and seconds > 0):
            raise RolloutError(f"run: seconds must be a positive number, got {seconds}")
        if len(self) == 0:
            raise RolloutError("run: no agents (add_agents first)")
        count = max(1, round(seconds * CONTROLLER_FPS))
        steps = [self.current()]
        for _ in tqdm(range(count), desc="rollout", unit="step", disable=not progress, leave=False):
            steps.append(self.step())
        return Trajectory.stack(steps)


GOAL_NAMES = tuple(BODY_JOINT_NAMES[j] for j in GOAL_JOINTS)


def goal_distance(joints: torch.Tensor, goal_world: torch.Tensor, goal_mask: torch.Tensor) -> torch.Tensor:
    """Mean distance ``[n]`` (m) of the given goal joints of ``joints [n, 22, 3]`` to ``goal_world [n, 5, 3]``
    (``goal_mask [n, 5]``); 0 where no joint is given."""
    d = torch.linalg.norm(joints[:, list(GOAL_JOINTS)] - goal_world, dim=-1)  # [n, 5]
    m = goal_mask.to(d.dtype)
    return (d * m).sum(dim=1) / m.sum(dim=1).clamp(min=1.0)


def state_poses(x: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """Body rotations ``[n, 22, 3]`` axis-angle of states ``x [n, 269]`` in frames ``frame [n, 4]``:
    the root turned into the world (z up), the rest parent-local as the state holds them."""
    p = STATE_LAYOUT.split(x)
    root = world_from_canonical(frame_heading(frame)) @ rot6d_to_matrix(p["root_rotation"])  # [n, 3, 3]
    local = rot6d_to_matrix(p["joint_rotations"].unflatten(-1, (21, 6)))  # [n, 21, 3, 3]
    return matrix_to_axis_angle(torch.cat([root[:, None], local], dim=1))


__all__ += ["StartError", "GoalError", "goal_distance", "state_poses", "penetrated_voxels"]
