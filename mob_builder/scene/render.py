"""Pictures of a scene's occupancy at a time: a top view (height of the highest solid voxel per
column) and a side view (solid voxels per x-z cell, counted along y), ``mob-builder scene render``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.scene.base import Scene, SceneError


def render_scene(scene: Scene, out: str | Path, t: float = 0.0, title: str | None = None) -> Path:
    """Write a PNG of ``scene`` at time ``t`` (s): top and side views, axes in metres (world, z up)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise SceneError("mob-builder scene render needs matplotlib: pip install matplotlib") from exc
    volume, grid = scene.grid_at(t)
    origin, unit, (nx, ny, nz) = np.asarray(grid.origin), grid.unit, grid.shape
    z = origin[2] + unit * (np.arange(nz) + 1)  # top of each layer
    any_solid = volume.any(2)
    top_index = nz - 1 - np.argmax(volume[:, :, ::-1], axis=2)
    height = np.where(any_solid, z[top_index], np.nan)
    side = volume.sum(1)
    fig, (top, front) = plt.subplots(1, 2, figsize=(12, 5))
    image = top.imshow(height.T, origin="lower", cmap="viridis",
                       extent=[origin[0], origin[0] + nx * unit, origin[1], origin[1] + ny * unit])
    fig.colorbar(image, ax=top, label="top of solid (m)")
    top.set(xlabel="x (m)", ylabel="y (m)", title="top view")
    image = front.imshow(side.T, origin="lower", cmap="Greys", aspect="auto",
                         extent=[origin[0], origin[0] + nx * unit, origin[2], origin[2] + nz * unit])
    fig.colorbar(image, ax=front, label="solid voxels along y")
    front.set(xlabel="x (m)", ylabel="z (m)", title="side view (looking along +y)")
    fig.suptitle(title or f"{scene.name or 'scene'} at t = {t:g} s ({unit:g} m voxels, {nx} x {ny} x {nz})")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
