"""Goals of rollout agents: joint targets, waypoints and "sit on this object" (SAMP object YAML).

Every goal becomes what the controller reads: world targets ``[5, 3]`` m of the goal joints
(:data:`~mob_builder.conventions.GOAL_JOINTS`: root, left wrist, right wrist, left foot, right
foot) and a mask ``[5]`` (True = given). A goal is reached when the mean distance of the
given joints to their targets is under its radius (m).

* **Waypoints** ``[W, 3]`` are floor points (z = the floor's height): each is a root target
  at standing pelvis height above it; within the radius the next one becomes the goal.
* **Sit** (:class:`SitTarget`): a SAMP object YAML gives ``hip``, the sitting pelvis in the
  object's frame (m, z up), and optionally ``facing`` (a direction ``[x, y]`` or an angle in
  degrees from +x; default ``-y``, away from the backrest of SAMP's chairs and sofas). The goal
  is the root at the hip and both feet on the floor in front of it (:data:`SIT_FEET_FORWARD`,
  :data:`SIT_FEET_APART`), which tells the controller which way to face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from mob_builder.errors import MobError
from mob_builder.rotations import rotation_about_z

#: Sitting feet: this far in front of the hip (m) and this far apart (m), on the floor.
SIT_FEET_FORWARD = 0.45
SIT_FEET_APART = 0.24
#: Default radius (m) within which a goal counts as reached (the paper's success threshold).
GOAL_RADIUS = 0.2
#: Most bytes read from an object YAML.
MAX_OBJECT_BYTES = 1 << 20


class GoalError(MobError, ValueError):
    """A goal that cannot be used (NaN, outside the scene, unknown object, bad YAML)."""


@dataclass(frozen=True)
class SitTarget:
    """A place to sit in the world: ``hip [3]`` m (the sitting pelvis) and ``facing`` (rad from +x)."""

    hip: tuple[float, float, float]
    facing: float
    name: str = ""

    def goal(self, foot_height: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """World targets ``[5, 3]`` and mask ``[5]``: root at the hip, feet in front of it on the floor
        (``foot_height`` m above it: the foot joints' rest height)."""
        hip = np.asarray(self.hip, dtype=np.float64)
        forward = np.array([math.cos(self.facing), math.sin(self.facing), 0.0])
        right = np.array([forward[1], -forward[0], 0.0])
        floor = hip.copy()
        floor[2] = foot_height
        feet = floor + SIT_FEET_FORWARD * forward
        targets = np.zeros((5, 3))
        targets[0] = hip
        targets[3] = feet - 0.5 * SIT_FEET_APART * right  # left foot
        targets[4] = feet + 0.5 * SIT_FEET_APART * right
        return targets, np.array([True, False, False, True, True])


def find_object(name: str | Path, objects_dir: str | Path | None = None) -> Path:
    """The YAML of object ``name``: a path to a ``.yaml`` file, or a name (stem, or a unique prefix
    such as ``StraightChairs``) among the YAMLs of ``objects_dir``."""
    path = Path(name)
    if path.suffix in (".yaml", ".yml"):
        if not path.is_file():
            raise GoalError(f"{path}: no such object file")
        return path
    if objects_dir is None:
        raise GoalError(f"unknown object {str(name)!r}: give a .yaml path or an objects folder")
    folder = Path(objects_dir)
    found = sorted(folder.glob("*.yaml")) + sorted(folder.glob("*.yml"))
    exact = [p for p in found if p.stem == str(name)]
    hits = exact or [p for p in found if p.stem.startswith(str(name))]
    if len(hits) != 1:
        known = ", ".join(p.stem.split("_")[0] for p in found) or "none"
        how = "ambiguous" if hits else "unknown"
        raise GoalError(f"{how} object {str(name)!r} in {folder} (objects there: {known})")
    return hits[0]


def load_sit_target(name: str | Path, objects_dir: str | Path | None = None, position=(0.0, 0.0, 0.0),
                    yaw: float = 0.0) -> SitTarget:
    """The sit target of a SAMP object YAML (:func:`find_object`) placed in the world: turned by
    ``yaw`` (rad) about z, then moved to ``position`` (m, where the object's origin stands)."""
    path = find_object(name, objects_dir)
    if path.stat().st_size > MAX_OBJECT_BYTES:
        raise GoalError(f"{path}: over {MAX_OBJECT_BYTES} bytes; not an object YAML")
    try:
        data = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise GoalError(f"{path}: not readable YAML ({type(exc).__name__})") from None
    if not isinstance(data, dict) or "hip" not in data:
        raise GoalError(f"{path}: an object YAML needs a 'hip' entry (the sitting pelvis, [x, y, z] m)")
    try:
        hip = np.asarray(data["hip"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        hip = np.zeros(0)
    if hip.shape != (3,) or not np.isfinite(hip).all():
        raise GoalError(f"{path}: 'hip' must be three finite numbers, got {data['hip']!r}")
    facing = -math.pi / 2
    if "facing" in data:
        value = data["facing"]
        try:
            arr = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            arr = np.zeros(0)
        if arr.size == 1 and np.isfinite(arr).all():
            facing = math.radians(float(arr[0]))
        elif arr.size in (2, 3) and np.isfinite(arr).all() and np.hypot(arr[0], arr[1]) > 0:
            facing = math.atan2(arr[1], arr[0])
        else:
            raise GoalError(f"{path}: 'facing' must be an angle (deg) or a horizontal direction, got {value!r}")
    position = np.asarray(position, dtype=np.float64).reshape(3)
    if not (np.isfinite(position).all() and math.isfinite(yaw)):
        raise GoalError(f"{path}: object placement holds NaN or infinite values")
    world = rotation_about_z(yaw) @ hip + position
    return SitTarget(tuple(float(v) for v in world), facing + yaw, name=path.stem)


def check_targets(targets: np.ndarray, mask: np.ndarray, what: str) -> None:
    """GoalError unless ``targets [n, 5, 3]`` are finite where ``mask [n, 5]`` is set."""
    if targets.ndim != 3 or targets.shape[1:] != (5, 3) or mask.shape != targets.shape[:2]:
        raise GoalError(f"{what}: targets must be [n, 5, 3] with a mask [n, 5], got {list(targets.shape)} and "
                        f"{list(mask.shape)}")
    if not np.isfinite(targets[mask]).all():
        raise GoalError(f"{what}: targets hold NaN or infinite values")
