"""Top-down plot of rollout paths over a scene's occupancy, with goals and waypoints (matplotlib, Agg)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hoi_controller.trajectory import Trajectory

#: Heights (m above the floor z = 0) whose solid voxels the plot shows: what a walker bumps into.
BAND = (0.1, 1.8)


def obstacle_map(volume: np.ndarray, origin, unit: float, band=BAND) -> np.ndarray:
    """``[X, Y]`` bool: columns of ``volume [X, Y, Z]`` (origin m, unit m) with solid in the height band."""
    z = origin[2] + (np.arange(volume.shape[2]) + 0.5) * unit
    keep = (z >= band[0]) & (z <= band[1])
    return volume[:, :, keep].any(axis=2) if keep.any() else np.zeros(volume.shape[:2], bool)


def plot_paths(path: str | os.PathLike, trajectory: Trajectory, volume: np.ndarray, grid,
               waypoints: np.ndarray | None = None, title: str = "") -> Path:
    """Write a PNG of every agent's root path (start o, end x) over the scene's obstacles at time 0,
    its last goal's given joints (stars) and ``waypoints [W, 3]`` (numbered)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    occupied = obstacle_map(volume, grid.origin, grid.unit)
    x0, y0 = grid.origin[0], grid.origin[1]
    x1, y1 = x0 + volume.shape[0] * grid.unit, y0 + volume.shape[1] * grid.unit
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.imshow(occupied.T, origin="lower", extent=(x0, x1, y0, y1), cmap="Greys", vmin=0, vmax=1.5)
    colors = plt.cm.tab10.colors
    for a in range(trajectory.ids.size):
        c = colors[a % len(colors)]
        root = trajectory.joints[a, :, 0]
        ax.plot(root[:, 0], root[:, 1], "-", color=c, lw=1.5, label=f"agent {int(trajectory.ids[a])}")
        ax.plot(root[0, 0], root[0, 1], "o", color=c)
        ax.plot(root[-1, 0], root[-1, 1], "x", color=c, ms=8)
        given = trajectory.goal_mask[a, 0]
        goal = trajectory.goal_world[a, 0][given]
        if goal.size:
            ax.plot(goal[:, 0], goal[:, 1], "*", color="red", ms=12, mec="k")
    if waypoints is not None and len(waypoints):
        w = np.asarray(waypoints)
        ax.plot(w[:, 0], w[:, 1], "s--", color="tab:orange", ms=6, lw=0.8, label="waypoints")
        for k, p in enumerate(w):
            ax.annotate(str(k + 1), (p[0], p[1]), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_title(title or "rollout (top view; grey: solid 0.1-1.8 m)")
    ax.legend(loc="upper right", fontsize=7)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path
