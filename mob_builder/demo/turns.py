"""Turning in place: stepping round by 90-180 degrees, the stance foot pivoting."""

from __future__ import annotations

import numpy as np

from mob_builder.demo.parts import DEG, J, Pose, arm_swing, leg_angles, ramp
from mob_builder.rotations import axis_rotation


def turn(rng: np.random.Generator, t: np.ndarray, pose: Pose) -> np.ndarray:
    """Turning in place by 90-180 degrees, stepping: each foot in turn lifts, swings round with
    the body and is put down turned; the body turns only while one foot is in the air (the
    stance foot pivots), so both feet never twist on the floor together."""
    duration = float(t[-1])
    start = rng.uniform(0.3, 0.6)
    stop = duration - rng.uniform(0.3, 0.6)
    cadence = rng.uniform(0.9, 1.2)
    amp = ramp(t, start - 0.3, start + 0.2) * (1.0 - ramp(t, stop - 0.4, stop))
    u_left = cadence * (t - start)
    rate = np.zeros_like(t)
    for side, u in (("left", u_left), ("right", u_left + 0.5)):
        s = np.mod(u, 1.0)
        lift = np.where(s > 0.6, np.sin(np.pi * (s - 0.6) / 0.4) ** 2, 0.0) * amp
        leg_angles(pose, 25 * DEG * lift, 45 * DEG * lift, -15 * DEG * lift, side)
        rate += lift
    total = rng.choice([-1.0, 1.0]) * rng.uniform(90.0, 180.0) * DEG
    arm_swing(pose, 4 * DEG * amp * np.sin(2 * np.pi * u_left), -4 * DEG * amp * np.sin(2 * np.pi * u_left))
    # the shoulders lead the turn a little
    lead = 0.12 * total * (ramp(t, start, 0.5 * (start + stop)) - ramp(t, 0.5 * (start + stop), stop))
    pose.apply(J["spine3"], axis_rotation("y", lead))
    progress = np.cumsum(rate)
    return total * progress / max(progress[-1], 1e-9)
