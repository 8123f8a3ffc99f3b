"""IoU of our voxelization of trimesh's chair against its independent 32^3 binvox file.

Run: ``python bench/chair_iou.py [../shared/data/scenes/trimesh]``. binvox places voxel
``i`` at ``translate + (i + 0.5) * scale / dim`` (trimesh's ``scale / (dim - 1)`` is off by
one voxel over the grid), so our grid is ``origin = translate``, ``unit = scale / dim``.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from mob_builder.grid import VoxelGrid
from mob_builder.scene.mesh import clean_mesh, load_mesh
from mob_builder.scene.voxels import voxelize_mesh

REPO = Path(__file__).resolve().parents[1]  # ../shared lies beside it


def binvox_grid(path: Path) -> tuple[VoxelGrid, np.ndarray]:
    """Grid and ``[X, Y, Z]`` bool volume of a binvox file (trimesh decodes the runs)."""
    import trimesh

    header = path.read_bytes()[:1024].decode("latin1")
    translate = [float(v) for v in re.search(r"translate\s+(\S+)\s+(\S+)\s+(\S+)", header).groups()]
    scale = float(re.search(r"scale\s+(\S+)", header).group(1))
    dims = [int(v) for v in re.search(r"dim\s+(\d+)\s+(\d+)\s+(\d+)", header).groups()]
    volume = trimesh.load(str(path)).matrix.astype(bool)
    return VoxelGrid(tuple(translate), scale / dims[0], tuple(dims)), volume


def chair_iou(folder: Path) -> dict:
    grid, reference = binvox_grid(folder / "chair_model.binvox")
    mesh = clean_mesh(load_mesh(folder / "chair_model.obj"))
    out = {"grid_unit": grid.unit, "reference_voxels": int(reference.sum())}
    for name, fill in (("surface", False), ("iou", True)):
        ours = voxelize_mesh(mesh, grid, fill=fill)
        out[name] = float((ours & reference).sum() / (ours | reference).sum())
    return out


if __name__ == "__main__":
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO.parent / "shared/data/scenes/trimesh"
    result = chair_iou(folder)
    print(f"chair vs binvox at {result['grid_unit']:.5f} m: IoU {result['iou']:.3f} (surface + inside), "
          f"{result['surface']:.3f} (surface voxels only); reference has {result['reference_voxels']} voxels")
