"""Reaching: raising one arm toward a target in front of or above the body, then lowering it."""

from __future__ import annotations

import numpy as np

from mob_builder.demo.parts import DEG, J, Pose, ramp, segments, spine
from mob_builder.rotations import (
    axis_rotation,
    matrix_to_quat,
    quat_slerp,
    quat_to_matrix,
    rotation_between,
)


def reach(rng: np.random.Generator, t: np.ndarray, pose: Pose, hang: dict[str, float]) -> np.ndarray:
    """Raise one arm toward a random target in front of / above the body, then lower it.

    Long sequences reach twice (the second time with the other arm).
    """
    duration = float(t[-1])
    count = 2 if duration > 5.5 else 1
    side = "left" if rng.uniform() < 0.5 else "right"
    window = duration / count
    for n in range(count):
        if n == 1:
            side = "right" if side == "left" else "left"
        t0, t1, t2, t3 = segments(rng, window, (0.7, 1.3), (0.3, 1.0))
        s = ramp(t - n * window, t0, t1) * (1.0 - ramp(t - n * window, t2, t3))
        sign = 1.0 if side == "left" else -1.0  # body +x is the left side
        azimuth = rng.uniform(-20.0, 50.0) * DEG  # from straight ahead toward the arm's side
        elevation = rng.uniform(-10.0, 65.0) * DEG
        target = np.array([sign * np.sin(azimuth) * np.cos(elevation), np.sin(elevation),
                           np.cos(azimuth) * np.cos(elevation)])
        rest = np.array([sign, 0.0, 0.0])  # T-pose arm direction
        joint = J[f"{side}_shoulder"]
        # the shoulder currently holds the hanging rotation: slerp it to the pointing one
        # (target rotation applied in the shoulder's parent frame)
        aim = rotation_between(rest, target)
        q_from = matrix_to_quat(pose.rot[:, joint])
        q_to = matrix_to_quat(np.broadcast_to(aim, pose.rot[:, joint].shape))
        pose.rot[:, joint] = quat_to_matrix(quat_slerp(q_from, q_to, s))
        elbow = J[f"{side}_elbow"]
        straighten = axis_rotation("y", sign * hang["elbow"] * 0.8 * s)  # undo most of the resting bend
        pose.apply(elbow, straighten)
        lean = (rng.uniform(3.0, 10.0) * DEG * np.cos(elevation)) * s
        spine(pose, lean, head_level=0.5 * lean)
        pose.apply(J["spine3"], axis_rotation("y", -sign * rng.uniform(0.0, 10.0) * DEG * s * np.sin(azimuth)))
    return np.zeros_like(t)
