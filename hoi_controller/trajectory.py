"""What a rollout produces: one step of all agents (:class:`StepResult`) and a whole run
(:class:`Trajectory`, 10 FPS), turned into a 30 FPS :class:`~mob_builder.motion.MotionSequence`
(slerp of rotations, linear positions between steps) and written as an AMASS-style npz.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mob_builder.conventions import CONTROLLER_FPS, NUM_BODY_JOINTS, NUM_POSE_JOINTS
from mob_builder.motion import MotionSequence
from mob_builder.rotations import axis_angle_to_quat, quat_slerp, quat_to_axis_angle

#: AMASS's SMPL-H betas count; generated motion has the mannequin's neutral shape (zeros).
NUM_BETAS = 16


@dataclass
class StepResult:
    """One 10 FPS step of every live agent (rows in slot order), tensors on the engine's device.

    ids ``[N]`` int64; t ``[N]`` s (agent time after the step); joints ``[N, 22, 3]`` world m;
    poses ``[N, 22, 3]`` axis-angle (root global, world z up); trans ``[N, 3]`` m (pelvis minus
    the body's J0); reached, done ``[N]`` bool; goal_distance ``[N]`` m (mean over the goal's
    given joints; 0 without a goal); penetration ``[N]`` int64 (solid scene voxels the body
    occupies); goal_world ``[N, 5, 3]``, goal_mask ``[N, 5]`` (the goal in force after the step);
    timing: seconds of ``occupancy``, ``network``, ``field`` and ``other`` work of the step.
    :meth:`numpy` gives the same step as numpy arrays on the CPU (what a server sends on).
    """

    ids: torch.Tensor
    t: torch.Tensor
    joints: torch.Tensor
    poses: torch.Tensor
    trans: torch.Tensor
    reached: torch.Tensor
    done: torch.Tensor
    goal_distance: torch.Tensor
    penetration: torch.Tensor
    goal_world: torch.Tensor
    goal_mask: torch.Tensor
    timing: dict[str, float] = field(default_factory=dict)

    def numpy(self) -> StepResult:
        """This step with every array as numpy on the CPU (``timing`` shared)."""
        return dataclasses.replace(self, **{k: _as_numpy(getattr(self, k)) for k in ("ids", *_STACKED)})


_STACKED = ("t", "joints", "poses", "trans", "reached", "done", "goal_distance", "penetration", "goal_world",
            "goal_mask")


def _as_numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


@dataclass
class Trajectory:
    """A run of ``N`` agents over ``S`` 10 FPS steps, the start included (numpy, CPU).

    ids ``[N]``; every other array ``[N, S, ...]`` as in :class:`StepResult`; timing: the run's
    summed step timings (s).
    """

    ids: np.ndarray
    t: np.ndarray
    joints: np.ndarray
    poses: np.ndarray
    trans: np.ndarray
    reached: np.ndarray
    done: np.ndarray
    goal_distance: np.ndarray
    penetration: np.ndarray
    goal_world: np.ndarray
    goal_mask: np.ndarray
    timing: dict[str, float] = field(default_factory=dict)

    @classmethod
    def stack(cls, steps: list[StepResult]) -> Trajectory:
        timing: dict[str, float] = {}
        for s in steps:
            for k, v in s.timing.items():
                timing[k] = timing.get(k, 0.0) + v
        arrays = {k: torch.stack([getattr(s, k) for s in steps], dim=1).cpu().numpy() for k in _STACKED}
        return cls(ids=steps[0].ids.cpu().numpy(), timing=timing, **arrays)

    @property
    def steps(self) -> int:
        return int(self.t.shape[1])

    def row(self, agent: int) -> int:
        """Row of agent id ``agent``."""
        hits = np.flatnonzero(self.ids == agent)
        if hits.size == 0:
            raise KeyError(f"no agent {agent} in this trajectory (agents: {self.ids.tolist()})")
        return int(hits[0])

    def to_motion(self, agent: int, fps: float = 30.0) -> MotionSequence:
        """Agent ``agent``'s motion at ``fps`` (an integer multiple of 10): rotations slerped and
        positions linearly interpolated between the 10 FPS steps; hands flat, neutral shape."""
        r = self.row(agent)
        factor = round(fps / CONTROLLER_FPS)
        if factor < 1 or abs(factor * CONTROLLER_FPS - fps) > 1e-9:
            raise ValueError(f"fps must be a positive multiple of {CONTROLLER_FPS:g}, got {fps}")
        poses, trans = upsample(self.poses[r], self.trans[r], factor)
        full = np.zeros((poses.shape[0], NUM_POSE_JOINTS, 3), np.float32)
        full[:, :NUM_BODY_JOINTS] = poses
        return MotionSequence(poses=full, trans=trans, betas=np.zeros(NUM_BETAS), gender="neutral", fps=fps,
                              family="smplh", source=f"rollout agent {agent}", corpus="generated")


def upsample(poses: np.ndarray, trans: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """``poses [S, J, 3]`` axis-angle and ``trans [S, 3]`` at ``factor`` times the rate:
    ``(S - 1) * factor + 1`` frames, slerped / lerped, every ``factor``-th frame a given step."""
    steps = poses.shape[0]
    if steps == 1 or factor == 1:
        return poses.astype(np.float32), trans.astype(np.float32)
    times = np.arange((steps - 1) * factor + 1) / factor
    lo = np.minimum(np.floor(times).astype(np.int64), steps - 2)
    w = times - lo
    q = axis_angle_to_quat(poses)  # [S, J, 4]
    quat = quat_slerp(q[lo], q[lo + 1], np.broadcast_to(w[:, None], (len(times), poses.shape[1])))
    out_trans = trans[lo] * (1 - w)[:, None] + trans[lo + 1] * w[:, None]
    return quat_to_axis_angle(quat).astype(np.float32), out_trans.astype(np.float32)


def amass_arrays(motion: MotionSequence) -> dict[str, np.ndarray]:
    """AMASS SMPL-H npz members of ``motion``: ``poses [T, 156]``, ``trans [T, 3]``, ``betas [16]``,
    ``gender``, ``mocap_framerate`` (z up, as every AMASS reader expects)."""
    return {"poses": motion.poses.reshape(motion.num_frames, -1).astype(np.float64),
            "trans": motion.trans.astype(np.float64), "betas": np.zeros(NUM_BETAS),
            "gender": np.array(motion.gender), "mocap_framerate": np.array(float(motion.fps))}


def smplx_arrays(motion: MotionSequence) -> dict[str, np.ndarray]:
    """The same motion as smplx's forward arguments: ``global_orient [T, 3]``, ``body_pose [T, 63]``,
    ``left_hand_pose``/``right_hand_pose [T, 45]``, ``transl [T, 3]``, ``betas [1, 10]``, ``gender``,
    ``mocap_framerate``."""
    t = motion.num_frames
    return {"global_orient": motion.poses[:, 0].astype(np.float32),
            "body_pose": motion.poses[:, 1:NUM_BODY_JOINTS].reshape(t, -1).astype(np.float32),
            "left_hand_pose": motion.poses[:, 22:37].reshape(t, -1).astype(np.float32),
            "right_hand_pose": motion.poses[:, 37:52].reshape(t, -1).astype(np.float32),
            "transl": motion.trans.astype(np.float32), "betas": np.zeros((1, 10), np.float32),
            "gender": np.array(motion.gender), "mocap_framerate": np.array(float(motion.fps))}


def write_motion(path: str | os.PathLike, motion: MotionSequence, fmt: str = "amass") -> Path:
    """Write ``motion`` as ``fmt`` (``amass`` or ``smplx-dict``) npz to ``path`` (beside, then renamed)."""
    arrays = {"amass": amass_arrays, "smplx-dict": smplx_arrays}[fmt](motion)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return path
