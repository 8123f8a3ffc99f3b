"""Mirror augmentation (paper: every corpus but AMASS): reflect a MOB sample left-right.

The reflection is across the vertical world plane ``x = c`` through the centre of the
sample's volume (``c = origin_x + X * unit / 2``), i.e. across the body's sagittal plane
``x = 0`` of its own frame for the rotations:

* rotations: ``R -> M R M`` with ``M = diag(-1, 1, 1)`` for the root and every joint, and the
  left/right joints (hips ... wrists, and the two hands' fingers) swap places;
* positions: ``x -> 2c - x`` for joints (then left/right labels swap) and for the pelvis,
  so the translation becomes ``reflect(trans + J0) - J0`` (J0: the body's rest pelvis);
* the scene volume: reversed along x. The grid maps onto itself, so this is exact and
  needs no re-voxelization.
"""

from __future__ import annotations

import numpy as np

from mob_builder.conventions import BODY_MIRROR_PERMUTATION, MIRROR_PERMUTATION
from mob_builder.motion import MotionSequence
from mob_builder.record import SequenceRecord
from mob_builder.rotations import mirror_axis_angle
from mob_builder.splits import MIRROR_SUFFIX


def reflect_x(points: np.ndarray, plane_x: float) -> np.ndarray:
    """Reflect ``[..., 3]`` points across the plane ``x = plane_x``."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., 0] = 2.0 * plane_x - out[..., 0]
    return out


def mirror_poses(poses: np.ndarray) -> np.ndarray:
    """``[T, 52, 3]`` axis-angle -> mirrored poses (labels swapped, rotations reflected)."""
    return mirror_axis_angle(np.asarray(poses)[:, list(MIRROR_PERMUTATION)])


def mirror_joints(joints: np.ndarray, plane_x: float) -> np.ndarray:
    """``[T, 22, 3]`` positions -> reflected positions with left/right labels swapped."""
    return reflect_x(joints, plane_x)[:, list(BODY_MIRROR_PERMUTATION)]


def mirror_motion(motion: MotionSequence, plane_x: float, rest_pelvis: np.ndarray) -> MotionSequence:
    """The mirrored motion; ``rest_pelvis`` is the body's J0 ``[3]`` (pelvis = trans + J0)."""
    pelvis = motion.trans.astype(np.float64) + rest_pelvis
    trans = reflect_x(pelvis, plane_x) - rest_pelvis
    meta = dict(motion.meta, mirrored=True)
    return motion.replace(poses=mirror_poses(motion.poses).astype(np.float32), trans=trans.astype(np.float32), meta=meta)


def mirror_record(record: SequenceRecord, rest_pelvis: np.ndarray) -> SequenceRecord:
    """The mirrored copy of a processed sample, stored as its own sequence."""
    plane = record.grid.mirror_plane_x()
    info = dict(record.info)
    original = info["sequence_id"]
    info.update(sequence_id=original + MIRROR_SUFFIX, mirrored=True, mirror_of=original)
    rest = info.get("foot_rest_height")
    if rest is not None:  # left/right swap with the joints
        info["foot_rest_height"] = [rest[1], rest[0], rest[3], rest[2]]
    return SequenceRecord(
        motion=mirror_motion(record.motion, plane, np.asarray(rest_pelvis, dtype=np.float64)),
        joints=mirror_joints(record.joints, plane).astype(np.float32),
        grid=record.grid,
        scene=np.ascontiguousarray(record.scene[::-1]),
        info=info,
    )
