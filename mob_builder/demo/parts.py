"""Pieces every demo motion is built from: the pose container, smooth curves, shared poses.

Joint rotations are parent-local in the SMPL rest frame (y up, the body faces +z, its left
side at +x): hip flexion is negative about +x, knee flexion positive about +x, ankle
plantarflexion positive about +x, spine forward flexion positive about +x, lowering the left
(right) arm from the T-pose negative (positive) about +z, left (right) elbow flexion negative
(positive) about +y. Rotations are composed as matrices and converted to axis-angle once, at
the end (:meth:`Pose.flat`). Angles are radians; times are seconds.

Every motion kind (``walk``, ``turn``, ``sit``, ``crouch``, ``reach``) takes the generator,
the frame times ``t`` ``[T]`` and a :class:`Pose` already holding :func:`stand`; it bends the
body in its own frame (root slot: pelvis tilt only) and returns the root's heading change
``[T]`` (rad), which :func:`~mob_builder.demo.corpus.demo_motion` turns into the world root.
"""

from __future__ import annotations

import numpy as np

from mob_builder.conventions import (
    BODY_JOINT_NAMES,
    LEFT_HAND_SLICE,
    NUM_POSE_JOINTS,
    RIGHT_HAND_SLICE,
)
from mob_builder.rotations import axis_rotation, matrix_to_axis_angle

#: Body joint index by SMPL name.
J = {name: i for i, name in enumerate(BODY_JOINT_NAMES)}
DEG = np.pi / 180.0


class Pose:
    """Per-frame joint rotations ``[T, 52, 3, 3]``, composed as matrices."""

    def __init__(self, frames: int) -> None:
        self.rot = np.tile(np.eye(3), (frames, NUM_POSE_JOINTS, 1, 1))

    def apply(self, joint: int, rotation: np.ndarray) -> None:
        """Pre-multiply joint's local rotation: applied after (outside) what it holds."""
        self.rot[:, joint] = np.asarray(rotation) @ self.rot[:, joint]

    def flat(self) -> np.ndarray:
        """``[T, 156]`` float64 axis-angle in SMPL-H order."""
        aa = matrix_to_axis_angle(self.rot)
        return aa.reshape(aa.shape[0], -1).astype(np.float64)


# --------------------------------------------------------------------------- curves


def smoothstep(x: np.ndarray) -> np.ndarray:
    """Quintic 0 -> 1 over ``x`` in [0, 1] (clipped outside) with zero 1st and 2nd derivatives
    at both ends, so poses built from it start and stop without a jerk."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def ramp(t: np.ndarray, start: float, stop: float) -> np.ndarray:
    """0 before ``start``, 1 after ``stop``, smooth (C2) in between."""
    return smoothstep((t - start) / max(stop - start, 1e-6))


def segments(rng: np.random.Generator, duration: float, transition: tuple[float, float],
             hold: tuple[float, float]) -> tuple[float, float, float, float]:
    """Times (t0, t1, t2, t3) of lower-start, lower-end, rise-start, rise-end within duration."""
    lead = rng.uniform(0.3, 0.7)
    down = rng.uniform(*transition)
    up = rng.uniform(*transition)
    still = rng.uniform(*hold)
    tail = rng.uniform(0.3, 0.7)
    total = lead + down + still + up + tail
    scale = duration / total  # stretch or squeeze every phase to fill the duration
    lead, down, still, up = lead * scale, down * scale, still * scale, up * scale
    return lead, lead + down, lead + down + still, lead + down + still + up


# --------------------------------------------------------------------------- shared pose parts


def stand(pose: Pose, rng: np.random.Generator, frames: int) -> dict[str, float]:
    """Arms hanging, elbows slightly bent, fingers softly curled. Returns the parameters."""
    lower = rng.uniform(64.0, 74.0) * DEG
    elbow = rng.uniform(8.0, 20.0) * DEG
    ones = np.ones(frames)
    pose.apply(J["left_shoulder"], axis_rotation("z", -lower * ones))
    pose.apply(J["right_shoulder"], axis_rotation("z", lower * ones))
    pose.apply(J["left_elbow"], axis_rotation("y", -elbow * ones))
    pose.apply(J["right_elbow"], axis_rotation("y", elbow * ones))
    curl = rng.uniform(0.08, 0.3)
    for side, sign in ((LEFT_HAND_SLICE, -1.0), (RIGHT_HAND_SLICE, 1.0)):
        for k, joint in enumerate(range(side.start, side.stop)):
            segment = k % 3  # 1st, 2nd, 3rd phalanx
            thumb = k >= 12
            angle = curl * (0.4 if thumb else 1.0) * (0.8 + 0.3 * segment)
            pose.apply(joint, axis_rotation("z", sign * angle * ones))
    return {"lower": lower, "elbow": elbow}


def arm_swing(pose: Pose, forward_left: np.ndarray, forward_right: np.ndarray) -> None:
    """Swing hanging arms forward (+) / back (-) about body x, elbows bend more when forward."""
    pose.apply(J["left_shoulder"], axis_rotation("x", -forward_left))
    pose.apply(J["right_shoulder"], axis_rotation("x", -forward_right))
    pose.apply(J["left_elbow"], axis_rotation("y", -0.5 * np.maximum(forward_left, 0.0)))
    pose.apply(J["right_elbow"], axis_rotation("y", 0.5 * np.maximum(forward_right, 0.0)))


def leg_angles(pose: Pose, hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray, side: str) -> None:
    """Sagittal leg angles (rad): hip flexion, knee flexion, ankle plantarflexion."""
    pose.apply(J[f"{side}_hip"], axis_rotation("x", -hip))
    pose.apply(J[f"{side}_knee"], axis_rotation("x", knee))
    pose.apply(J[f"{side}_ankle"], axis_rotation("x", ankle))


def spine(pose: Pose, flexion: np.ndarray, head_level: np.ndarray | None = None) -> None:
    """Forward trunk flexion (rad) spread over the three spine joints; head keeps ``head_level``
    (rad of the total lean compensated at neck and head)."""
    for name, share in (("spine1", 0.4), ("spine2", 0.3), ("spine3", 0.3)):
        pose.apply(J[name], axis_rotation("x", share * flexion))
    if head_level is not None:
        pose.apply(J["neck"], axis_rotation("x", -0.5 * head_level))
        pose.apply(J["head"], axis_rotation("x", -0.5 * head_level))


def lower_body(pose: Pose, thigh: np.ndarray, shank: np.ndarray, pelvis_pitch: np.ndarray) -> None:
    """Both legs from thigh angle (rad forward from vertical), shank forward tilt (knee ahead
    of the ankle) and pelvis pitch, keeping the foot flat on the floor (sitting, crouching)."""
    hip = pelvis_pitch + thigh
    knee = thigh + shank
    ankle = -shank  # dorsiflexion keeps the sole level
    for side in ("left", "right"):
        leg_angles(pose, hip, knee, ankle, side)
    pose.rot[:, 0] = axis_rotation("x", pelvis_pitch)
