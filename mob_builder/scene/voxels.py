"""Meshes as occupancy volumes: surface voxels, inside by winding number, an optional floor.

:func:`voxelize_mesh` marks every voxel a triangle passes through (:mod:`~mob_builder.scene.raster`)
and every voxel whose centre the winding number puts inside a part
(:mod:`~mob_builder.scene.winding`). :func:`mesh_scene` sizes a grid around the mesh (refusing
one over a voxel budget before allocating it), adds the floor on request and returns a
:class:`~mob_builder.scene.base.StaticScene`.
"""

from __future__ import annotations

import math

import numpy as np

from mob_builder.canonical.volumes import grid_coordinates
from mob_builder.grid import VoxelGrid
from mob_builder.scene.base import MAX_SCENE_VOXELS, SceneError, StaticScene
from mob_builder.scene.mesh import SceneMesh, clean_mesh
from mob_builder.scene.raster import surface_voxels
from mob_builder.scene.spec import finite_number
from mob_builder.scene.winding import inside_voxels

#: Free space kept around a mesh on every horizontal side (m), so agents can walk around it.
DEFAULT_MARGIN = 1.0
#: Height of free space kept above the floor (m), at least, so that a body fits.
HEADROOM = 2.5


def voxelize_mesh(mesh: SceneMesh, grid: VoxelGrid, fill: bool = True) -> np.ndarray:
    """Occupancy ``[X, Y, Z]`` bool (True = solid) of a cleaned mesh (world m) on ``grid``.

    Surface voxels (any overlap with a triangle) and, with ``fill``, voxels whose centre has a
    winding number of at least 1/2 in absolute value for some part
    (:func:`~mob_builder.scene.winding.inside_voxels`).
    """
    coords = grid_coordinates(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(grid.origin), grid.unit)
    occupied = surface_voxels(coords[mesh.faces], grid.shape)
    if fill:
        part = mesh.part if mesh.part is not None else np.zeros(len(mesh.faces), dtype=np.int64)
        occupied |= inside_voxels(coords, mesh.faces, part, grid.shape, skip=occupied)
    return occupied


def detect_floor(mesh: SceneMesh, unit: float) -> float:
    """Height (m) of the floor surface a mesh stands on.

    The lowest level of upward-facing faces (normal within 18 degrees of +z, levels binned at
    ``unit / 2``) that covers at least a quarter of the mesh's xy bounding box with at most 2 %
    of the vertices below it (a room's floor slab, not a sofa's seat above its base); without
    one, the lowest vertex (furniture released standing on z = 0).
    """
    v = mesh.vertices
    tri = v[mesh.faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    up = cross[:, 2] > 0.95 * np.maximum(2 * area, 1e-30)
    lower, upper = mesh.bounds
    footprint = max(float(np.prod(upper[:2] - lower[:2])), 1e-12)
    if up.any():
        z = tri[up, :, 2].mean(1)
        step = unit / 2
        level = np.floor((z - lower[2]) / step).astype(np.int64)
        weight = np.bincount(level, weights=area[up])
        for candidate in np.nonzero(weight >= 0.25 * footprint)[0]:
            height = float(np.average(z[level == candidate], weights=area[up][level == candidate]))
            if (v[:, 2] < height - step).mean() <= 0.02:
                return height
    return float(lower[2])


def mesh_grid(lower: np.ndarray, upper: np.ndarray, unit: float, where: str, margin: float = DEFAULT_MARGIN,
              floor: float | None = None, max_voxels: int = MAX_SCENE_VOXELS) -> VoxelGrid:
    """The grid for a scene whose geometry spans ``[lower, upper]`` (m).

    ``margin`` m of free space on every horizontal side; vertically from two voxels below
    ``floor`` (one below the geometry without a floor) to :data:`HEADROOM` above the floor or
    the geometry's top plus a voxel, whichever is higher. The origin sits on a multiple of
    ``unit``. Raises :class:`SceneError` naming ``where`` and the size before allocating a grid
    over ``max_voxels``.
    """
    if not (math.isfinite(unit) and unit > 0):
        raise SceneError(f"{where}: voxel unit must be a positive number of metres, got {unit}")
    lower = np.asarray(lower, dtype=np.float64).copy()
    upper = np.asarray(upper, dtype=np.float64).copy()
    if not (np.isfinite(lower).all() and np.isfinite(upper).all()):
        raise SceneError(f"{where}: the scene's bounds {lower.tolist()} .. {upper.tolist()} are not finite")
    base = lower[2] if floor is None else min(lower[2], floor)
    lower[:2] -= margin
    upper[:2] += margin
    lower[2] = (floor - 2 * unit) if floor is not None else lower[2] - unit
    upper[2] = max(upper[2] + unit, base + HEADROOM)
    origin = np.floor(lower / unit) * unit
    shape = np.maximum(np.ceil((upper - origin) / unit - 1e-9), 1)
    count = float(np.prod(shape))
    if count > max_voxels:
        size = " x ".join(f"{v:.2f}" for v in upper - lower)
        raise SceneError(f"{where}: a {size} m scene at {unit} m is {' x '.join(str(int(s)) for s in shape)} = "
                         f"{count:,.0f} voxels (limit {max_voxels:,}); use a coarser --unit or raise --max-voxels")
    return VoxelGrid(tuple(origin), unit, tuple(int(s) for s in shape))


def floor_height(floor, mesh: SceneMesh, unit: float, where: str) -> float | None:
    """``floor`` as a height (m): None (no floor), ``"auto"`` (:func:`detect_floor`) or a number."""
    if floor is None or floor == "none":
        return None
    if floor == "auto":
        return detect_floor(mesh, unit)
    try:
        return finite_number(floor, f"{where}: floor")
    except SceneError:
        raise SceneError(f"{where}: floor {floor!r} is not 'auto', 'none' or a finite height in metres") from None


def fill_floor(volume: np.ndarray, grid: VoxelGrid, height: float) -> None:
    """Mark solid, in place, every voxel whose centre lies below ``height`` (m)."""
    centres = grid.origin[2] + grid.unit * (np.arange(grid.shape[2]) + 0.5)
    volume[:, :, centres < height] = True


def mesh_scene(mesh: SceneMesh, unit: float, floor=None, margin: float = DEFAULT_MARGIN,
               max_voxels: int = MAX_SCENE_VOXELS, name: str = "", clean: bool = True) -> StaticScene:
    """A static scene from a mesh (world m, z up): cleaned, voxelized at ``unit`` m, floor on request.

    ``floor``: None (the volume is the mesh alone), ``"auto"`` (everything below the detected
    floor surface is solid) or a height in metres.
    """
    where = name or mesh.name or "mesh"
    if clean:
        mesh = clean_mesh(mesh, where)
    height = floor_height(floor, mesh, unit, where)
    lower, upper = mesh.bounds
    grid = mesh_grid(lower, upper, unit, where, margin=margin, floor=height, max_voxels=max_voxels)
    volume = voxelize_mesh(mesh, grid)
    if height is not None:
        fill_floor(volume, grid, height)
    return StaticScene(volume, grid, name=where)
