"""The paper's goal-reaching metrics (Table 1, section 4.1) as batched functions over trajectories.

Every function takes ``N`` clips at once: world joints ``joints [N, T, 22, 3]`` (m, z up, SMPL's
22 body joints), a frame rate ``fps`` (the controller's 10 FPS or the store's 30 FPS; say which),
per-clip ``lengths [N]`` (frames that are real; the rest of ``T`` is padding and never read) and
the goal ``targets [N, 5, 3]`` (world m, in :data:`~mob_builder.conventions.GOAL_JOINTS` order:
root, left/right wrist, left/right foot) with ``mask [N, 5]`` (joints that are part of the goal).

Definitions (paper section 4.1; where the paper is silent the choice is stated):

* **pose distance** ``d[n, t]``: mean Euclidean distance (m) of the masked goal joints to the goal;
* **reached**: the first frame with ``d < 0.20 m`` *and* fewer than 50 penetrated voxels in that
  frame ("the average Euclidean distance ... lower than 20 centimeters and less than 50 voxels
  are penetrated"); **Suc** = the fraction of clips reached; **Time** (s) = that frame's time
  ``t / fps``, successful clips only;
* **DT** (cm): the minimum over the clip of ``d``;
* **FS** (%): GAMMA's rule: a frame skates when a foot joint (left/right ``foot``) that is on
  the ground in this and the previous frame (height above the floor minus its rest height below
  :data:`~mob_builder.canonical.features.CONTACT_HEIGHT`, 5 cm, the controller's contact rule)
  moves horizontally faster than 7.5 cm/s; the percentage of frames (from the second) that skate;
* **PEN**: solid scene voxels (at the scene's own unit) the body occupies, per frame, averaged
  over the clip. A voxel is occupied when it holds a vertex of the posed body mesh
  (:func:`body_penetration`), MOB's rule (1): every voxel holding a vertex of a captured frame
  is free in MOB's scene, so a GT clip scores exactly 0. It under-counts deep penetration that
  puts no vertex in a solid voxel (a wall through the torso still puts its surface in);
* **ERP** (m): edit distance with real penalty (Chen and Ng 2004) between generated and GT
  end-effector trajectories, each expressed relative to the clip's start root position (the gap
  element is that start point), averaged over the 5 end effectors. Generated trajectories are
  cut after their (last) closest approach to the goal (what comes after is standing at the goal or
  wandering off, which the GT clip, ending at its goal, does not have; the GT scores 0).
  Reference only (not "lower is better").

:func:`clip_metrics` computes all of them per clip; :func:`aggregate` gives the table row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from mob_builder.canonical.features import CONTACT_HEIGHT
from mob_builder.canonical.volumes import SceneVolumes
from mob_builder.conventions import FOOT_JOINTS, GOAL_JOINTS

#: Success radius on the mean goal-joint distance (m, paper).
SUCCESS_RADIUS = 0.20
#: A frame with this many penetrated voxels or more cannot count as reaching the goal (paper).
SUCCESS_MAX_VOXELS = 50
#: Foot speed above which a grounded foot skates (m/s, GAMMA's 7.5 cm/s).
SKATE_SPEED = 0.075
#: The two foot joints (toe bases) FS watches, as indices into FOOT_JOINTS' joints.
SKATE_JOINTS: tuple[int, ...] = FOOT_JOINTS[2:]
#: Columns of :func:`aggregate` in the paper's Table 1 order, with their units.
TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("suc", "Suc %"), ("dt", "DT cm"), ("time", "Time s"), ("fs", "FS %"), ("pen", "PEN"), ("erp", "ERP"),
)


def _valid(lengths: np.ndarray, frames: int) -> np.ndarray:
    """``[N, T]`` bool: frame ``t < lengths[n]``."""
    return np.arange(frames)[None, :] < np.asarray(lengths)[:, None]


def pose_distance(joints: np.ndarray, targets: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``[N, T]`` m: mean distance of the masked goal joints of ``joints [N, T, 22, 3]`` to
    ``targets [N, 5, 3]`` (``mask [N, 5]`` bool; a clip with an empty mask gets NaN)."""
    ends = np.asarray(joints, np.float64)[:, :, list(GOAL_JOINTS)]  # [N, T, 5, 3]
    gap = np.linalg.norm(ends - np.asarray(targets, np.float64)[:, None], axis=-1)  # [N, T, 5]
    weight = np.asarray(mask, bool)[:, None, :].astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (gap * weight).sum(-1) / weight.sum(-1)


def first_reach(distance: np.ndarray, penetration: np.ndarray, lengths: np.ndarray,
                radius: float = SUCCESS_RADIUS, max_voxels: int = SUCCESS_MAX_VOXELS) -> np.ndarray:
    """``[N]`` int: first frame with ``distance < radius`` and ``penetration < max_voxels``, -1 if none."""
    ok = (distance < radius) & (np.asarray(penetration) < max_voxels) & _valid(lengths, distance.shape[1])
    return np.where(ok.any(axis=1), ok.argmax(axis=1), -1)


def min_distance(distance: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``[N]`` m: the smallest pose distance over each clip's real frames."""
    return np.where(_valid(lengths, distance.shape[1]), distance, np.inf).min(axis=1)


def foot_skate(joints: np.ndarray, fps: float, lengths: np.ndarray, foot_rest: np.ndarray,
               floor: np.ndarray | float = 0.0, speed: float = SKATE_SPEED) -> np.ndarray:
    """``[N]`` fraction (0..1) of frames ``1..L-1`` in which a grounded foot skates (GAMMA).

    ``foot_rest [N, 4]`` or ``[4]``: rest heights (m) of the FOOT_JOINTS above the sole (the
    store's ``foot_rest_height``); ``floor`` ``[N]`` or scalar: floor height (m, MOB: 0).
    """
    feet = np.asarray(joints, np.float64)[:, :, list(SKATE_JOINTS)]  # [N, T, 2, 3]
    rest = np.broadcast_to(np.asarray(foot_rest, np.float64), (feet.shape[0], 4))[:, 2:]  # the two feet
    height = feet[..., 2] - np.broadcast_to(np.asarray(floor, np.float64), (feet.shape[0],))[:, None, None]
    grounded = (height - rest[:, None, :]) < CONTACT_HEIGHT  # [N, T, 2]
    moved = np.linalg.norm(np.diff(feet[..., :2], axis=1), axis=-1) * fps  # [N, T-1, 2] m/s
    skating = (grounded[:, 1:] & grounded[:, :-1] & (moved > speed)).any(axis=-1)  # [N, T-1]
    valid = _valid(np.asarray(lengths) - 1, skating.shape[1])
    counted = np.maximum(valid.sum(axis=1), 1)
    return (skating & valid).sum(axis=1) / counted


def mean_per_frame(values: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``[N]``: mean of ``values [N, T]`` over each clip's real frames."""
    valid = _valid(lengths, values.shape[1])
    return np.where(valid, values, 0).sum(axis=1) / np.maximum(valid.sum(axis=1), 1)


def erp(a: np.ndarray, a_lengths: np.ndarray, b: np.ndarray, b_lengths: np.ndarray,
        gap: np.ndarray) -> np.ndarray:
    """``[N]`` edit distance with real penalty between point sequences, batched.

    ``a [N, Ta, K, 3]``, ``b [N, Tb, K, 3]`` (m) with real lengths ``a_lengths``, ``b_lengths``
    ``[N]``; ``gap [N, 3]`` the gap element. ERP is computed per track ``k`` (Euclidean ground
    distance) and averaged over the ``K`` tracks. Dynamic programme over ``Ta x Tb`` cells, each
    step vectorised over ``N x K``.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    n, ta, k = a.shape[:3]
    tb = b.shape[1]
    g = np.asarray(gap, np.float64)[:, None, :]
    da = np.linalg.norm(a - g[:, None], axis=-1)  # [N, Ta, K] cost of deleting a_i
    db = np.linalg.norm(b - g[:, None], axis=-1)  # [N, Tb, K]
    cross = np.linalg.norm(a[:, :, None] - b[:, None], axis=-1)  # [N, Ta, Tb, K]
    cost = np.empty((ta + 1, tb + 1, n, k))
    cost[0, 0] = 0.0
    cost[1:, 0] = np.cumsum(da, axis=1).transpose(1, 0, 2)
    cost[0, 1:] = np.cumsum(db, axis=1).transpose(1, 0, 2)
    for i in range(1, ta + 1):
        row, above = cost[i], cost[i - 1]
        match = above[:-1] + cross[:, i - 1].transpose(1, 0, 2)  # [Tb, N, K]
        delete = above[1:] + da[:, i - 1][None]
        best = np.minimum(match, delete)
        for j in range(1, tb + 1):  # the insertion term chains along the row
            row[j] = np.minimum(best[j - 1], row[j - 1] + db[:, j - 1])
    la = np.asarray(a_lengths, np.int64)
    lb = np.asarray(b_lengths, np.int64)
    return cost[la, lb, np.arange(n)].mean(axis=-1)


#: A vertex within this distance (m) of a free voxel does not penetrate: float rounding of a posed
#: vertex (posing from the stored, floor-shifted translation) moves points on a voxel face.
FACE_TOLERANCE = 1e-4
#: Bodies handled per array pass of :func:`body_penetration` (bounds its ``[rows, V, 8]`` temporaries).
PENETRATION_ROWS = 8
_KEY_BITS = 20  # voxel keys: 20 bits per axis, indices within +-2^19 of the volume


def body_penetration(vertices: torch.Tensor | np.ndarray, scenes: SceneVolumes,
                     volume_index: torch.Tensor | np.ndarray | None = None,
                     tolerance: float = FACE_TOLERANCE) -> torch.Tensor:
    """``[B]`` int64: distinct solid voxels of ``scenes`` that hold a vertex of each body.

    ``vertices [B, V, 3]`` world m, one posed body per row; ``volume_index [B]`` the scene volume
    of each row (default: row ``b`` -> volume ``b``). Voxels outside a volume count as solid
    (the edge of the known world is a wall), each distinct voxel once. A vertex counts only if
    every point within ``tolerance`` of it (the 8 corners of that cube) is solid, so MOB's own
    frames, whose vertices freed their voxels, score 0 whatever the rounding of their posing.
    (The rollout's live per-step count, :func:`hoi_controller.rollout.penetrated_voxels`, samples
    tubes around the skeleton instead of a posed mesh.)
    """
    verts = torch.as_tensor(vertices)
    rows = verts.shape[0]
    index = torch.arange(rows) if volume_index is None else torch.as_tensor(volume_index, dtype=torch.int64)
    index = index.to(scenes.device)
    verts = verts.to(scenes.device, torch.float32)
    corners = torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=torch.float32,
                           device=scenes.device)
    offset, width = 1 << (_KEY_BITS - 1), 1 << _KEY_BITS
    counts = []
    for start in range(0, rows, PENETRATION_ROWS):
        part, where = verts[start:start + PENETRATION_ROWS], index[start:start + PENETRATION_ROWS]
        origin = scenes.origins[where].to(torch.float32)[:, None, :]
        scale = (1.0 / scenes.units[where]).to(torch.float32)[:, None, None]
        coords = (part - origin) * scale  # [b, V, 3] voxels (the voxelizer's float32 rounding)
        ijk = torch.floor(coords).to(torch.int64)
        inside = scenes.solid_voxels(where, ijk)  # [b, V]
        slack = tolerance * scale[:, 0, 0]  # [b] voxels
        frac = coords - ijk.to(torch.float32)
        near = inside & ((frac < slack[:, None, None]) | (frac > 1.0 - slack[:, None, None])).any(dim=-1)
        if bool(near.any()):  # the few solid vertices near a face: solid all around them?
            bi, vi = torch.nonzero(near, as_tuple=True)
            around = torch.floor(coords[bi, vi][:, None, :] + corners * slack[bi, None, None]).to(torch.int64)
            inside[bi, vi] = scenes.solid_voxels(where[bi], around).all(dim=1)
        key = ((ijk[..., 0] + offset) * width + (ijk[..., 1] + offset)) * width + (ijk[..., 2] + offset)
        key = torch.where(inside, key, torch.full_like(key, -1)).sort(dim=1).values
        new = torch.ones_like(inside)
        new[:, 1:] = key[:, 1:] != key[:, :-1]
        counts.append((new & (key >= 0)).sum(dim=1))
    return torch.cat(counts) if counts else torch.zeros(0, dtype=torch.int64)


def clip_metrics(joints: np.ndarray, fps: float, lengths: np.ndarray, targets: np.ndarray, mask: np.ndarray,
                 penetration: np.ndarray, foot_rest: np.ndarray, gt_joints: np.ndarray, gt_fps: float,
                 gt_lengths: np.ndarray, floor: np.ndarray | float = 0.0) -> dict[str, np.ndarray]:
    """Per-clip metrics ``{name: [N]}`` of trajectories ``joints [N, T, 22, 3]`` at ``fps``.

    ``penetration [N, T]`` voxels per frame (:func:`body_penetration`); ``gt_joints
    [N, Tg, 22, 3]`` at ``gt_fps`` with ``gt_lengths``: the GT clips (for ERP, resampled to
    ``fps`` by striding when ``gt_fps`` is a multiple of it). Keys: ``reached`` (bool),
    ``time`` (s, NaN if not reached), ``dt`` (cm), ``fs`` (%), ``pen`` (voxels/frame),
    ``erp`` (m), ``start_distance`` (m, start root to goal root, for plots).
    """
    joints = np.asarray(joints, np.float64)
    lengths = np.asarray(lengths, np.int64)
    distance = pose_distance(joints, targets, mask)
    reach = first_reach(distance, penetration, lengths)
    reached = reach >= 0
    start = joints[:, 0, 0]  # start root position [N, 3]
    masked = np.where(_valid(lengths, distance.shape[1]), distance, np.inf)
    closest = distance.shape[1] - 1 - masked[:, ::-1].argmin(axis=1)  # the last frame of the closest approach
    cut = closest + 1
    stride = max(int(round(gt_fps / fps)), 1)
    gt = np.asarray(gt_joints, np.float64)[:, ::stride]
    gt_len = (np.asarray(gt_lengths) - 1) // stride + 1
    ends = list(GOAL_JOINTS)
    return {
        "reached": reached,
        "time": np.where(reached, reach / fps, np.nan),
        "dt": 100.0 * min_distance(distance, lengths),
        "fs": 100.0 * foot_skate(joints, fps, lengths, foot_rest, floor),
        "pen": mean_per_frame(np.asarray(penetration, np.float64), lengths),
        "erp": erp(joints[:, :, ends], cut, gt[:, :, ends], gt_len, start),
        "start_distance": np.linalg.norm(np.asarray(targets, np.float64)[:, 0, :2] - start[:, :2], axis=-1),
    }


def aggregate(per_clip: dict[str, Sequence]) -> dict[str, float]:
    """The table row from :func:`clip_metrics`' arrays (possibly concatenated over batches):
    ``suc`` (%), ``dt`` (cm), ``time`` (s, successful clips; NaN if none), ``fs`` (%), ``pen``,
    ``erp`` (m), ``clips``."""
    reached = np.asarray(per_clip["reached"], bool)
    times = np.asarray(per_clip["time"], np.float64)[reached]

    def mean(key: str) -> float:
        values = np.asarray(per_clip[key], np.float64)
        return float(values.mean()) if values.size else math.nan

    return {"clips": int(reached.size), "suc": 100.0 * float(reached.mean()) if reached.size else math.nan,
            "dt": mean("dt"), "time": float(times.mean()) if times.size else math.nan, "fs": mean("fs"),
            "pen": mean("pen"), "erp": mean("erp")}
