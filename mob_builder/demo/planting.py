"""Feet on the floor: the root translation that plants a posed sequence without sliding.

The pose says *how* the body bends; where it is comes from posing the whole sequence once at
zero translation and solving for ``trans`` per frame (:func:`plant`):

* **height**: ``trans_z = -(lowest vertex z)``, so the lowest vertex of every frame lies on
  ``z = 0`` (no floating, no sinking);
* **horizontal**: the root moves by minus the mean horizontal displacement of the vertices
  touching the floor (soft weights ``exp(-height / 3 mm)`` over vertices within 1.5 cm of
  it), i.e. the material points in contact do not slide. For walks this *derives* the root's
  velocity from the stance foot's motion relative to the pelvis by forward kinematics (it
  comes out at the designed speed, and the contact vertices' median speed is ~1 cm/s); for
  sitting, crouching and reaching it keeps both feet planted while the pelvis moves back and
  down; turning in place pivots about the stance foot.

Posing is done on frames subsampled to about 30 FPS (one batched ``pose`` call per sequence)
and ``trans`` is linearly interpolated to the file's rate, so a 250 FPS, 8 s file costs the
same as a 30 FPS one. With the real SMPL-H body the floor would differ by a few centimetres
(the builder re-floors every sequence at its lowest vertex anyway).
"""

from __future__ import annotations

import numpy as np

from mob_builder.body.base import BodyModel
from mob_builder.motion import MotionSequence, from_flat_poses

#: Height of the lowest vertex above z = 0 in every frame (metres).
FLOOR_CLEARANCE = 0.0
#: Frames are posed at about this rate for planting, then trans is interpolated.
PLANT_FPS = 30.0


def plant(poses: np.ndarray, fps: float, body: BodyModel, source: str = "demo") -> np.ndarray:
    """Root translation ``[T, 3]`` that keeps ``poses`` ``[T, 156]`` on the floor without sliding.

    The sequence is posed once (on frames subsampled to about :data:`PLANT_FPS`) at zero
    translation. Per posed frame, ``z`` puts the lowest vertex at :data:`FLOOR_CLEARANCE`;
    horizontally the root moves by minus the mean horizontal displacement of the vertices in
    floor contact (weights ``exp(-h / 3 mm)`` for vertex height ``h < 1.5 cm`` above the
    frame's lowest vertex, averaged over the two frames of each step), so contact points stay
    put. The result is interpolated linearly to every frame; it starts at ``x = y = 0``.
    ``fps`` is the rate of ``poses`` (frames/s); ``body`` is the model that poses them.
    """
    frames = poses.shape[0]
    step = max(1, int(round(fps / PLANT_FPS)))
    idx = np.unique(np.concatenate([np.arange(0, frames, step), [frames - 1]]))
    seq = MotionSequence(
        poses=from_flat_poses(poses[idx], "smplh", source), trans=np.zeros((len(idx), 3)),
        betas=np.zeros(0), gender="neutral", fps=fps / step, family="smplh", source=source,
    )
    vertices = body.pose(seq, 0, len(idx)).vertices  # [k, V, 3] float32, trans = 0
    lowest = vertices[..., 2].min(axis=1)
    height = vertices[..., 2] - lowest[:, None]
    near = height < 0.015
    # only vertices near the floor in either frame of a step matter: gather those sparsely
    step_k, vert = np.nonzero(near[1:] | near[:-1])
    weight = 0.5 * (np.where(near[step_k, vert], np.exp(-height[step_k, vert] / 0.003), 0.0)
                    + np.where(near[step_k + 1, vert], np.exp(-height[step_k + 1, vert] / 0.003), 0.0))
    moved = vertices[step_k + 1, vert, :2] - vertices[step_k, vert, :2]
    steps = len(idx) - 1
    total = np.bincount(step_k, weights=weight, minlength=steps)
    slide = np.stack([np.bincount(step_k, weights=weight * moved[:, c], minlength=steps) for c in range(2)], axis=1)
    slide = slide / total[:, None]
    sub = np.zeros((len(idx), 3))
    sub[1:, :2] = -np.cumsum(slide, axis=0)
    sub[:, 2] = FLOOR_CLEARANCE - lowest
    frame = np.arange(frames)
    return np.stack([np.interp(frame, idx, sub[:, c]) for c in range(3)], axis=1)
