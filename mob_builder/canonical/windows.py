"""Training windows of one sequence: every controller step at each of the three 10 FPS phase
offsets, with its features and ground-truth canonical occupancy (compute only: numpy and torch).

Storing them is :mod:`mob_builder.store.windows`' job; the arrays are the window columns of
:mod:`mob_builder.store.schema` (``mob-builder schema`` prints them as a table).
"""

from __future__ import annotations

import numpy as np
import torch

from mob_builder.canonical.features import frame_heading, run_features_np
from mob_builder.canonical.occupancy import canonical_occupancy, pack_occupancy
from mob_builder.canonical.volumes import SceneVolumes
from mob_builder.conventions import CONTROLLER_STRIDE

MIN_RUN_STEPS = 5  # two of history, one window, two of targets


def sequence_windows(joints: np.ndarray, poses: np.ndarray, foot_rest: np.ndarray, volume: SceneVolumes,
                     soft_contacts: bool = False) -> dict[str, np.ndarray]:
    """Windows of one sequence (30 FPS ``joints [T, 22, 3]``, ``poses [T, 52, 3]``), all phases.

    ``volume`` holds the sequence's scene as volume 0. Returns the per-window arrays of the
    window columns of ``store.schema`` (without sequence, mirrored, split) plus ``runs``
    ``[(phase, offset, length)]``.
    """
    parts: dict[str, list] = {k: [] for k in ("x", "h", "y", "goal_world", "frame", "occupancy", "frame_index",
                                              "phase", "step")}
    runs = []
    total = 0
    for phase in range(CONTROLLER_STRIDE):
        index = np.arange(phase, joints.shape[0], CONTROLLER_STRIDE)
        if index.size < MIN_RUN_STEPS:
            continue
        f = run_features_np(joints[index], poses[index], foot_rest, soft_contacts)
        steps = f["step"]
        root = torch.as_tensor(joints[index[steps], 0], dtype=torch.float32)
        heading = frame_heading(torch.as_tensor(f["frame"], dtype=torch.float32))
        occ = canonical_occupancy(volume, torch.zeros(len(steps), dtype=torch.int64), root, heading)
        for key in ("x", "h", "y", "goal_world", "frame"):
            parts[key].append(f[key])
        parts["occupancy"].append(pack_occupancy(occ))
        parts["frame_index"].append(index[steps].astype(np.int32))
        parts["phase"].append(np.full(len(steps), phase, np.int8))
        parts["step"].append(steps.astype(np.int32))
        runs.append((phase, total, len(steps)))
        total += len(steps)
    if not runs:
        return {"runs": []}
    out = {k: np.concatenate(v) for k, v in parts.items()}
    out["runs"] = runs
    return out
