"""Walks along a straight line, an arc or an S-curve, designed in the ground frame.

Walks are not joint-angle curves: feet are placed one stride apart, each stance foot rolls
heel -> flat -> ball (toes kept flat) without slipping while the hip passes over it at
constant speed, the swing foot follows a minimum-jerk path that starts and ends at rest on the
floor, the pelvis height follows what the stance legs can reach (a 3.5-5 cm bob), and two-link
leg IK on the body's measured leg geometry (:func:`measure_legs`) turns that into
hip/knee/ankle/toe angles (:func:`walk`). Lengths are metres, angles radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mob_builder.conventions import NUM_POSE_JOINTS
from mob_builder.demo.parts import DEG, J, Pose, arm_swing, leg_angles, smoothstep, spine
from mob_builder.motion import MotionSequence
from mob_builder.rotations import axis_rotation

WALK_KINDS: tuple[str, ...] = ("walk_straight", "walk_arc", "walk_scurve")
#: Toes-up foot pitches (rad) at which :attr:`Leg.heel_heights` are measured.
HEEL_PITCHES = np.linspace(-40.0, 0.0, 41) * DEG


@dataclass(frozen=True)
class Leg:
    """Sagittal geometry of one leg in the body's rest pose (metres).

    thigh, shank: hip->knee and knee->ankle as (down, forward); ankle_height: ankle above the
    sole; heel_back: heel pivot behind the ankle (on the sole); ball: the toe joint (about
    which the foot rolls before toe-off) as (forward, down) from the ankle.
    """

    thigh: tuple[float, float]
    shank: tuple[float, float]
    ankle_height: float
    heel_back: float
    ball: tuple[float, float]
    hip_drop: float = 0.0  # hip joint below the pelvis joint
    hip_forward: float = 0.0  # hip joint ahead of the pelvis joint
    #: ankle height above the floor when the foot is pitched toes-up by HEEL_PITCHES[i]
    heel_heights: tuple[float, ...] = ()

    def heel_height(self, pitch: np.ndarray) -> np.ndarray:
        """Ankle height over the floor for toes-up pitch (rad, <= 0): exact lowest point."""
        return np.interp(pitch, HEEL_PITCHES, self.heel_heights)

    @property
    def reach(self) -> float:
        return float(np.hypot(*self.thigh) + np.hypot(*self.shank))


def measure_legs(body) -> dict[str, Leg]:
    """Both legs' rest geometry (``{"left": Leg, "right": Leg}``) measured from ``body``'s
    rest joints and mesh (one 2-frame ``pose`` call, about 0.1 s)."""
    zero = MotionSequence(poses=np.zeros((2, NUM_POSE_JOINTS, 3)), trans=np.zeros((2, 3)),
                          betas=np.zeros(0), gender="neutral", fps=30.0, family="smplh",
                          source="demo:rest")
    rest = body.pose(zero, 0, 1)  # body frame: y up, z forward, left at +x
    joints = rest.joints[0].astype(np.float64)
    pelvis = joints[0]
    vertices = rest.vertices[0].astype(np.float64)
    sole = vertices[:, 1].min()
    legs = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        hip, knee, ankle, toe = (joints[J[f"{side}_{name}"]] for name in ("hip", "knee", "ankle", "foot"))
        on_sole = (vertices[:, 1] < sole + 0.01) & (sign * vertices[:, 0] > 0.0)
        foot = vertices[(vertices[:, 1] < ankle[1] + 0.03) & (sign * vertices[:, 0] > 0.0)]
        fwd, up = foot[:, 2] - ankle[2], foot[:, 1] - ankle[1]
        heights = [float(-np.min(-fwd * np.sin(p) + up * np.cos(p))) for p in HEEL_PITCHES]
        legs[side] = Leg(
            thigh=(float(hip[1] - knee[1]), float(knee[2] - hip[2])),
            shank=(float(knee[1] - ankle[1]), float(ankle[2] - knee[2])),
            ankle_height=float(ankle[1] - sole),
            heel_back=float(ankle[2] - vertices[on_sole, 2].min()),
            ball=(float(toe[2] - ankle[2]), float(ankle[1] - toe[1])),
            heel_heights=tuple(heights),
            hip_drop=float(pelvis[1] - hip[1]),
            hip_forward=float(hip[2] - pelvis[2]),
        )
    return legs


def leg_ik(leg: Leg, forward: np.ndarray, down: np.ndarray, pelvis_pitch: np.ndarray | float,
           foot_pitch: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two-link sagittal IK: ankle at (forward, down) from the hip, sole pitched ``foot_pitch``
    (+ = toes down). Returns hip flexion, knee flexion, ankle plantarflexion (rad)."""
    a, b = np.hypot(*leg.thigh), np.hypot(*leg.shank)
    rest_thigh = np.arctan2(leg.thigh[1], leg.thigh[0])  # forward angle from straight down
    rest_shank = np.arctan2(leg.shank[1], leg.shank[0])
    d = np.clip(np.hypot(forward, down), 0.3, 0.9995 * (a + b))
    line = np.arctan2(forward, down)
    at_hip = np.arccos(np.clip((a * a + d * d - b * b) / (2 * a * d), -1.0, 1.0))
    at_ankle = np.arccos(np.clip((b * b + d * d - a * a) / (2 * b * d), -1.0, 1.0))
    thigh = line + at_hip  # knee ahead of the hip-ankle line
    shank = line - at_ankle
    hip = thigh - rest_thigh + pelvis_pitch
    knee = thigh - rest_thigh + rest_shank - shank
    ankle = foot_pitch - pelvis_pitch + hip - knee
    return hip, knee, ankle


def rotate_sagittal(point: tuple[float, float], pitch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(forward, up) offset turned by foot pitch (+ = toes down)."""
    c, s = np.cos(pitch), np.sin(pitch)
    return point[0] * c + point[1] * s, -point[0] * s + point[1] * c


def stance_ankle(leg: Leg, place: np.ndarray, w: np.ndarray, heel_pitch: float, toe_pitch: float,
                 heel_end: float = 0.12, toe_start: float = 0.5) -> tuple[np.ndarray, ...]:
    """Ankle (forward, height) in the ground frame and sole pitch during stance.

    ``place``: forward position of the ankle while the foot is flat; ``w`` in [0, 1] runs over
    stance. The foot rolls without slipping: about the heel from ``-heel_pitch`` (toes up) to
    flat by ``heel_end``, flat until ``toe_start``, then about the ball to ``toe_pitch``.
    """
    heel = smoothstep(w / heel_end)
    toe = smoothstep((w - toe_start) / (1.0 - toe_start))
    pitch = -heel_pitch * (1.0 - heel) + toe_pitch * toe
    hf, _ = rotate_sagittal((leg.heel_back, leg.ankle_height), pitch)  # pivot about the heel
    bf, bz = rotate_sagittal((-leg.ball[0], leg.ball[1]), pitch)
    forward = np.where(pitch < 0, place - leg.heel_back + hf, place + leg.ball[0] + bf)
    height = np.where(pitch < 0, leg.heel_height(np.minimum(pitch, 0.0)), leg.ankle_height - leg.ball[1] + bz)
    return forward, height, pitch


def gaussian_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur (``sigma`` in frames) of ``x`` after a min filter of the kernel's width,
    so the result never exceeds ``x`` (a smooth lower envelope)."""
    if sigma < 0.5:
        return x
    radius = int(2.5 * sigma) + 1
    padded = np.pad(x, radius, mode="edge")
    eroded = np.lib.stride_tricks.sliding_window_view(padded, 2 * radius + 1).min(axis=1)
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    kernel /= kernel.sum()
    return np.convolve(np.pad(eroded, radius, mode="edge"), kernel, mode="valid")


def walk(kind: str, rng: np.random.Generator, t: np.ndarray, pose: Pose,
         geometry: dict[str, Leg]) -> np.ndarray:
    """Walking along a straight line, an arc or an S-curve. Returns the heading change per frame.

    The gait is built in the ground frame of a straight walk at constant speed ``v``: feet are
    placed one stride ``v / cadence`` apart, roll heel -> flat -> ball while in stance (60 % of
    the cycle) and swing on a minimum-jerk path with zero ground speed at lift-off and
    touch-down; the hip height follows the stance leg(s) (nearly straight knee), and two-link
    IK turns the ankle targets into hip/knee/ankle angles. Heading changes are applied on the
    root afterwards; :func:`~mob_builder.demo.planting.plant` re-derives the actual root path
    from the feet. The walk is at speed from the first frame (like a clip cut out of a longer
    take). ``geometry`` is :attr:`~mob_builder.demo.body.DemoBody.legs`.
    """
    duration = float(t[-1])
    fps = (len(t) - 1) / duration
    speed = rng.uniform(0.95, 1.25)
    cadence = 0.78 + 0.14 * speed + rng.uniform(-0.02, 0.02)  # gait cycles per second (2 steps)
    stance = 0.6
    heel_pitch = rng.uniform(12.0, 18.0) * DEG
    toe_pitch = rng.uniform(40.0, 50.0) * DEG
    lift = rng.uniform(0.05, 0.08)
    pitch = rng.uniform(1.0, 5.0) * DEG  # pelvis forward tilt
    hip_x = speed * t  # hip forward position in the ground frame
    phase0 = rng.uniform(0.0, 1.0)
    stride = speed / cadence
    over = 0.42  # the hip passes over the flat-foot ankle at this fraction of stance
    legs = {}
    for side, offset in (("left", 0.0), ("right", 0.5)):
        u = phase0 + offset + cadence * t
        cycle = np.floor(u)
        r = u - cycle
        place = stride * (cycle + over * stance - phase0 - offset)  # = speed * t at that phase
        leg = geometry[side]
        sf, sz, sp = stance_ankle(leg, place, np.clip(r / stance, 0.0, 1.0), heel_pitch, toe_pitch)
        f0, z0, p0 = stance_ankle(leg, place, np.ones_like(r), heel_pitch, toe_pitch)
        f1, z1, p1 = stance_ankle(leg, place + stride, np.zeros_like(r), heel_pitch, toe_pitch)
        s = np.clip((r - stance) / (1.0 - stance), 0.0, 1.0)
        blend = smoothstep(s)
        wf = f0 + (f1 - f0) * blend
        wz = z0 + (z1 - z0) * blend + lift * np.sin(np.pi * s ** 0.6) ** 2
        wp = p0 + (p1 - p0) * smoothstep(s)
        in_stance = r < stance
        foot_pitch = np.where(in_stance, sp, wp)
        # toes stay level (flat on the floor while the foot rolls over the ball)
        toes = -np.maximum(foot_pitch, 0.0)
        legs[side] = (np.where(in_stance, sf, wf), np.where(in_stance, sz, wz), foot_pitch, in_stance, toes)
    # hip height: as high as the stance legs allow with the knee nearly straight
    limit = np.full(len(t), np.inf)
    for side, (forward, height, *_) in legs.items():  # swing legs too: heels must reach the floor
        leg = geometry[side]
        room = np.sqrt(np.maximum((0.995 * leg.reach) ** 2 - (forward - hip_x - leg.hip_forward) ** 2, 0.0))
        limit = np.minimum(limit, height + room + leg.hip_drop)
    # cap the rise at mid-stance (the knee stays a little bent): a 3.5-5 cm pelvis bob
    limit = np.minimum(limit, np.percentile(limit, 5) + rng.uniform(0.035, 0.05))
    pelvis_z = gaussian_smooth(limit, 0.025 * fps) - 0.003  # pelvis joint over the floor
    thighs = {}
    for side, (forward, height, foot_pitch, in_stance, toes) in legs.items():
        leg = geometry[side]
        pose.apply(J[f"{side}_foot"], axis_rotation("x", toes))
        hip, knee, ankle = leg_ik(leg, forward - hip_x - leg.hip_forward,
                                   pelvis_z - leg.hip_drop - height, pitch, foot_pitch)
        leg_angles(pose, hip, knee, ankle, side)
        thighs[side] = hip
    swing = rng.uniform(0.5, 0.9)
    mean = 0.5 * (thighs["left"] + thighs["right"])
    # each arm swings with the opposite leg
    arm_swing(pose, swing * (thighs["right"] - mean), swing * (thighs["left"] - mean))
    lean = rng.uniform(2.0, 6.0) * DEG
    spine(pose, lean * np.ones_like(t), head_level=(lean + pitch) * np.ones_like(t))
    pose.apply(J["spine3"], axis_rotation("y", 0.3 * (thighs["left"] - thighs["right"])))  # chest counter-rotates
    pose.rot[:, 0] = axis_rotation("x", pitch * np.ones_like(t))  # body-frame pelvis tilt
    progress = t / duration
    if kind == "walk_straight":
        turn = rng.uniform(-8.0, 8.0) * DEG * progress  # a barely bending line
    elif kind == "walk_arc":
        turn = rng.choice([-1.0, 1.0]) * rng.uniform(60.0, 150.0) * DEG * smoothstep(progress * 1.2 - 0.1)
    else:
        turn = rng.choice([-1.0, 1.0]) * rng.uniform(25.0, 45.0) * DEG * np.sin(2 * np.pi * progress)
    return turn
