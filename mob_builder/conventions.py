"""Conventions every part of MOB shares: frame, units, rates, joint order, axis letters.

World frame
    Right-handed, **z up**, metres. Gravity is -z. The floor of every stored sequence is
    ``z = 0`` at the lowest body vertex over all of its frames.
Rates
    Stored motion is at :data:`TARGET_FPS` (30 FPS); the controller runs at
    :data:`CONTROLLER_FPS` (10 FPS, every third stored frame).
Rotations
    Body-model parameters are axis-angle (radians, parent-local); the controller uses the
    6D representation of Zhou et al. (first two columns of the rotation matrix).
Occupancy
    ``True`` means solid scene, i.e. space the body never entered. A volume is described by
    its origin (world position of the *min corner* of voxel ``(0, 0, 0)``, metres), its unit
    (edge of a cubic voxel, metres) and its shape ``(X, Y, Z)``; voxel ``(i, j, k)`` covers
    ``origin + unit * [i, i+1) x [j, j+1) x [k, k+1)``.

Axis letters used in shape docstrings
    T frames, J joints, V vertices, F faces, B batch, S sequences, N total frames in a
    shard, X/Y/Z voxel grid axes, K rollout steps, D feature width.
"""

from __future__ import annotations

#: The one stored frame rate (frames/s): every stored sequence is resampled to it. A constant,
#: not a setting: the controller's stride, the store's conventions and ``validate`` derive from it.
TARGET_FPS: float = 30.0
CONTROLLER_FPS: float = 10.0
#: Stored frames per controller step (3).
CONTROLLER_STRIDE: int = round(TARGET_FPS / CONTROLLER_FPS)
if CONTROLLER_STRIDE * CONTROLLER_FPS != TARGET_FPS:  # the controller steps on stored frames only
    raise ValueError(f"TARGET_FPS ({TARGET_FPS}) must be an integer multiple of CONTROLLER_FPS ({CONTROLLER_FPS})")

DEFAULT_UNIT: float = 0.04  # metres per voxel for sequence volumes (paper: u)
DEFAULT_PADDING: float = 0.08  # metres of free-space margin around the body's bounding box
#: Longest source sequence ingested by default (``--max-seconds``), seconds at its source rate:
#: posing is the expensive part (a million frames: over 15 minutes), so a longer file is refused
#: before it starts.
MAX_SEQUENCE_SECONDS: float = 3600.0
#: At most this many source files per shard (``--shard-size``).
DEFAULT_SHARD_SIZE: int = 32

#: SMPL's 22 body joints, in SMPL order. Index 0 is the pelvis (root).
BODY_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)
NUM_BODY_JOINTS: int = 22

#: Parent of each body joint (-1 for the root).
BODY_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
)

#: Finger joints of one hand in SMPL-H / SMPL-X / MANO order (index, middle, pinky, ring,
#: thumb; three each).
NUM_HAND_JOINTS: int = 15

#: Stored pose layout: root + 21 body joints + 15 left-hand + 15 right-hand joints.
#: This is SMPL-H's ``poses[:, :156]`` reshaped to ``[T, 52, 3]``; SMPL sources fill the
#: hands with zeros, SMPL-X sources drop jaw and eyes (they do not move the body's volume).
NUM_POSE_JOINTS: int = NUM_BODY_JOINTS + 2 * NUM_HAND_JOINTS  # 52
LEFT_HAND_SLICE = slice(NUM_BODY_JOINTS, NUM_BODY_JOINTS + NUM_HAND_JOINTS)
RIGHT_HAND_SLICE = slice(NUM_BODY_JOINTS + NUM_HAND_JOINTS, NUM_POSE_JOINTS)


def _mirror_permutation() -> tuple[int, ...]:
    body = list(range(NUM_BODY_JOINTS))
    for i, name in enumerate(BODY_JOINT_NAMES):
        if name.startswith("left_"):
            j = BODY_JOINT_NAMES.index("right_" + name[len("left_"):])
            body[i], body[j] = j, i
    left = list(range(LEFT_HAND_SLICE.start, LEFT_HAND_SLICE.stop))
    right = list(range(RIGHT_HAND_SLICE.start, RIGHT_HAND_SLICE.stop))
    return tuple(body + right + left)


#: ``mirrored[i] = original[MIRROR_PERMUTATION[i]]`` over the 52 stored pose joints.
MIRROR_PERMUTATION: tuple[int, ...] = _mirror_permutation()
#: The same over the 22 body joints.
BODY_MIRROR_PERMUTATION: tuple[int, ...] = MIRROR_PERMUTATION[:NUM_BODY_JOINTS]

#: Body-model families a source sequence can come from.
FAMILIES: tuple[str, ...] = ("smpl", "smplh", "smplx")

#: End effectors used for trajectories and goals: root, both hands (wrists), both feet.
GOAL_JOINTS: tuple[int, ...] = (
    0, BODY_JOINT_NAMES.index("left_wrist"), BODY_JOINT_NAMES.index("right_wrist"),
    BODY_JOINT_NAMES.index("left_foot"), BODY_JOINT_NAMES.index("right_foot"),
)
FOOT_JOINTS: tuple[int, ...] = (
    BODY_JOINT_NAMES.index("left_ankle"), BODY_JOINT_NAMES.index("right_ankle"),
    BODY_JOINT_NAMES.index("left_foot"), BODY_JOINT_NAMES.index("right_foot"),
)
