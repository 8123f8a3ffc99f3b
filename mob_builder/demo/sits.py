"""Sitting down on a (virtual) chair and standing up again, both feet planted."""

from __future__ import annotations

import numpy as np

from mob_builder.demo.parts import DEG, J, Pose, arm_swing, lower_body, ramp, segments, spine
from mob_builder.rotations import axis_rotation


def sit(rng: np.random.Generator, t: np.ndarray, pose: Pose) -> np.ndarray:
    """Sit down on a (virtual) chair and stand up again."""
    t0, t1, t2, t3 = segments(rng, float(t[-1]), (1.1, 1.7), (1.0, 2.5))
    s = ramp(t, t0, t1) * (1.0 - ramp(t, t2, t3))
    transit = np.sin(np.pi * s) ** 2  # 1 half-way down / up (seat-off), 0 standing and seated
    thigh = rng.uniform(95.0, 106.0) * DEG * s  # seated: knees a little above the hips
    shank = rng.uniform(0.0, 8.0) * DEG * s + rng.uniform(10.0, 18.0) * DEG * transit
    pitch = rng.uniform(-4.0, 6.0) * DEG * s + rng.uniform(25.0, 40.0) * DEG * transit
    lower_body(pose, thigh, shank, pitch)
    trunk = rng.uniform(5.0, 15.0) * DEG * transit
    spine(pose, trunk, head_level=0.6 * (pitch + trunk))
    # arms come forward during the transfer, hands rest on the thighs when seated
    arm_swing(pose, 40 * DEG * transit + 30 * DEG * s, 40 * DEG * transit + 30 * DEG * s)
    pose.apply(J["left_elbow"], axis_rotation("y", -30 * DEG * s))
    pose.apply(J["right_elbow"], axis_rotation("y", 30 * DEG * s))
    return np.zeros_like(t)
