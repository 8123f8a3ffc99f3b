"""Crouching (a deep squat, heels down) and coming back up, both feet planted."""

from __future__ import annotations

import numpy as np

from mob_builder.demo.parts import DEG, Pose, arm_swing, lower_body, ramp, segments, spine


def crouch(rng: np.random.Generator, t: np.ndarray, pose: Pose) -> np.ndarray:
    """Crouch (deep squat, heels down) and come back up."""
    t0, t1, t2, t3 = segments(rng, float(t[-1]), (0.9, 1.5), (0.3, 1.2))
    s = ramp(t, t0, t1) * (1.0 - ramp(t, t2, t3))
    thigh = rng.uniform(100.0, 125.0) * DEG * s
    shank = rng.uniform(28.0, 38.0) * DEG * s
    pitch = rng.uniform(25.0, 40.0) * DEG * s
    lower_body(pose, thigh, shank, pitch)
    trunk = rng.uniform(5.0, 15.0) * DEG * s
    spine(pose, trunk, head_level=0.7 * (pitch + trunk))
    reach = rng.uniform(40.0, 75.0) * DEG * s  # arms forward for balance
    arm_swing(pose, reach, reach)
    return np.zeros_like(t)
