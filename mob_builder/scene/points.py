"""Scans as occupancy: point clouds (``.ply`` vertices, ``.npz`` ``points``) as scanners ship them.

A scan sees surfaces only. Occupancy from points:

* **surface**: every voxel within ``thickness`` (m, per axis) of a point is solid; the default,
  one voxel, closes the gaps between neighbouring points of a scan sampled at about the
  voxel size;
* **floor**: detected as the lowest dense horizontal layer (the lowest z bin of one voxel
  holding at least a quarter as many points as the densest bin; its median height), or
  given; everything below it is solid;
* **free space is carved** from the floor up to the first surface in each column, and
  between surfaces: the scanner saw through it (space never seen, behind or under
  surfaces, is treated as free too, so a sofa scanned from above is its shell).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from mob_builder.rotations import Y_UP_TO_Z_UP
from mob_builder.scene.base import MAX_SCENE_VOXELS, SceneError, StaticScene
from mob_builder.scene.mesh import MAX_EXTENT_M, UNITS, UP_AXES
from mob_builder.scene.voxels import DEFAULT_MARGIN, fill_floor, mesh_grid

#: Most points read from one file.
MAX_POINTS = 200_000_000


def load_points(path: str | os.PathLike, units: str = "m", up: str = "z") -> np.ndarray:
    """Points ``[N, 3]`` float64 (m, z up) of a ``.ply`` (its vertices) or ``.npz`` (``points [N, 3]``)."""
    path = Path(path)
    if units not in UNITS or up not in UP_AXES:
        raise SceneError(f"{path}: units {units!r} / up {up!r} must be one of {sorted(UNITS)} / {list(UP_AXES)}")
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                if "points" not in data.files:
                    raise SceneError(f"{path}: no 'points' member (found {sorted(data.files)})")
                points = data["points"]
        except (OSError, ValueError) as exc:
            raise SceneError(f"{path}: not a readable point cloud ({exc})") from None
    else:
        import trimesh

        try:
            loaded = trimesh.load(str(path), process=False)
        except Exception as exc:  # trimesh raises many types for damaged files
            raise SceneError(f"{path}: not a readable point cloud ({type(exc).__name__}: {exc})") from None
        points = getattr(loaded, "vertices", None)
        if points is None:
            raise SceneError(f"{path}: holds no points")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or not np.issubdtype(points.dtype, np.number):
        raise SceneError(f"{path}: points must be a numeric [N, 3] array, got {points.dtype} {points.shape}")
    if len(points) == 0:
        raise SceneError(f"{path}: the point cloud is empty")
    if len(points) > MAX_POINTS:
        raise SceneError(f"{path}: {len(points):,} points (limit {MAX_POINTS:,})")
    points = points.astype(np.float64) * UNITS[units]
    if not np.isfinite(points).all():
        raise SceneError(f"{path}: points are not all finite (NaN or inf)")
    if up == "y":
        points = points @ Y_UP_TO_Z_UP.T
    extent = points.max(0) - points.min(0)
    if extent.max() > MAX_EXTENT_M:
        raise SceneError(f"{path}: the points span {' x '.join(f'{v:.4g}' for v in extent)} m (more than "
                         f"{MAX_EXTENT_M:g} m): wrong units? (--units cm|mm)")
    return points


def detect_floor_points(points: np.ndarray, unit: float) -> float:
    """Height (m) of the lowest dense horizontal layer of a scan (see the module docstring)."""
    z = points[:, 2]
    bins = np.floor((z - z.min()) / unit).astype(np.int64)
    counts = np.bincount(bins)
    lowest = int(np.nonzero(counts >= 0.25 * counts.max())[0][0])
    return float(np.median(z[bins == lowest]))


def points_scene(points: np.ndarray, unit: float, thickness: float | None = None, floor="auto",
                 margin: float = DEFAULT_MARGIN, max_voxels: int = MAX_SCENE_VOXELS, name: str = "scan") -> StaticScene:
    """A static scene from scan points ``[N, 3]`` (m, z up); ``floor``: ``"auto"``, None or a height (m)."""
    thickness = unit if thickness is None else float(thickness)
    if not (math.isfinite(thickness) and thickness >= 0):
        raise SceneError(f"{name}: surface thickness must be >= 0 m, got {thickness}")
    if floor == "auto":
        height = detect_floor_points(points, unit)
    elif floor is None or floor == "none":
        height = None
    else:
        height = float(floor)
    grid = mesh_grid(points.min(0), points.max(0), unit, name, margin=margin, floor=height, max_voxels=max_voxels)
    volume = np.zeros(grid.shape, dtype=bool)
    origin = np.asarray(grid.origin)
    lo = np.floor((points - thickness - origin) / unit).astype(np.int64)
    hi = np.floor((points + thickness - origin) / unit).astype(np.int64)
    reach = int((hi - lo).max()) + 1
    shape = np.asarray(grid.shape)
    for dx in range(reach):  # offsets within every point's box; the box is (2 thickness / unit + 1) wide
        for dy in range(reach):
            for dz in range(reach):
                index = lo + (dx, dy, dz)
                ok = (index <= hi).all(1) & (index >= 0).all(1) & (index < shape).all(1)
                volume[tuple(index[ok].T)] = True
    if height is not None:
        fill_floor(volume, grid, height)
    return StaticScene(volume, grid, name=name)
