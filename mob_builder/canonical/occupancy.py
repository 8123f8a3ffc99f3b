"""Canonical occupancy (paper section 3.3): the scene around the body as the controller sees it.

A cubic grid of ``cells = 25`` cells of ``cell_size = 0.08`` m (a 2 m cube), axis-aligned with
the canonical frame (x right, y forward, z up), centred at the root (height included) and
shifted ``cells / 4`` cells (0.5 m) forward. A cell is **occupied** when it intersects solid
scene: we test a lattice of ``(m + 1)^3`` points spanning the closed cell, corners included,
spaced ``cell_size / m`` with ``m = ceil(cell_size / unit)`` (27 points at a 4 cm scene unit;
neighbouring cells share their boundary points, so a grid costs ``(25 m + 1)^3`` lookups).
Points no further apart than a scene voxel mean every voxel that meets an axis-aligned cell
holds one of them, so the test is exact for headings that are multiples of 90 degrees; it
never marks a cell that touches no solid voxel, and at other headings it misses voxels that
touch a cell only in a sliver at its rotated corners (tested against an exact separating-axis
reference: 99.3-99.9 % of cells agree on real MOB volumes). Points outside the scene volume count as
solid (authors' code), so the edge of the known world is a wall.

Scene volumes come as one :class:`~mob_builder.canonical.volumes.SceneVolumes` batch (the
store's packed bits, as the loader ships them; looked up in their padded dense form, prepared
once per batch and shared with the field and the losses). The same function serves the
windows build (CPU), the training rollouts (CPU or GPU) and inference.

Cell ``(i, j, k)`` is bit ``(i * 25 + j) * 25 + k`` of the flattened grid (i along x/right,
j along y/forward, k along z/up); 15,625 bits pack into 1,954 bytes.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from mob_builder.canonical.features import world_from_canonical
from mob_builder.canonical.volumes import SceneVolumes, unpack_bits, voxel_index

CELLS = 25
CELL_SIZE = 0.08
FORWARD_SHIFT_CELLS = CELLS / 4
NUM_CELLS = CELLS**3
PACKED_BYTES = (NUM_CELLS + 7) // 8  # 1954


def cell_centres(cells: int = CELLS, cell_size: float = CELL_SIZE, dtype=torch.float32, device=None) -> torch.Tensor:
    """Cell centres in the canonical frame, relative to the root: ``[cells^3, 3]`` metres, in
    bit order (cell ``(i, j, k)`` is row ``(i * cells + j) * cells + k``)."""
    ticks = (torch.arange(cells, dtype=dtype, device=device) - (cells - 1) / 2) * cell_size
    grid = torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), dim=-1).reshape(-1, 3)
    grid[:, 1] += FORWARD_SHIFT_CELLS * cell_size * (cells / CELLS)
    return grid


def lattice_ticks(unit: float, cells: int = CELLS, cell_size: float = CELL_SIZE, dtype=torch.float32,
                  device=None) -> tuple[torch.Tensor, int]:
    """Test-point coordinates along one axis, relative to the grid centre, and ``m``.

    Cell ``i`` spans ticks ``i*m .. i*m + m`` (``m + 1`` points, ends shared with its
    neighbours): ``cells * m + 1`` ticks spaced ``cell_size / m``.
    """
    m = max(1, math.ceil(cell_size / unit - 1e-9))
    ticks = torch.arange(cells * m + 1, dtype=dtype, device=device) * (cell_size / m) - cells * cell_size / 2
    return ticks, m


def canonical_occupancy(volumes: SceneVolumes, volume_index: torch.Tensor, root: torch.Tensor,
                        heading: torch.Tensor, cells: int = CELLS, cell_size: float = CELL_SIZE,
                        chunk: int = 32) -> torch.Tensor:
    """Occupancy ``[B, cells^3]`` bool of the canonical grids of ``B`` poses.

    volume_index ``[B]``: which volume of ``volumes`` each pose stands in; root ``[B, 3]``:
    world pelvis position (m); heading ``[B]``: canonical heading (rad). All scene volumes of
    one call must share one unit (the test lattice depends on it). The test points of all
    cells form one lattice of ``(cells * m + 1)^3`` points (neighbouring cells share their
    faces), so each point is looked up once and each cell is the OR of its ``(m+1)^3`` block.
    """
    units = torch.unique(volumes.units[volume_index])
    if units.numel() != 1:
        raise ValueError("canonical_occupancy: volumes of one call must share a unit")
    device = root.device
    dtype = torch.float64 if root.dtype == torch.float64 else torch.float32
    ticks, m = lattice_ticks(float(units[0]), cells, cell_size, dtype, device)
    shift = FORWARD_SHIFT_CELLS * cell_size * (cells / CELLS)
    gx, gy = torch.meshgrid(ticks, ticks + shift, indexing="ij")  # canonical x (right), y (forward)
    lattice_xy = torch.stack([gx, gy], dim=-1)  # [L, L, 2]
    out = []
    for start in range(0, root.shape[0], chunk):
        stop = start + chunk
        vol = volume_index[start:stop]
        r = root[start:stop].to(dtype)
        rot = world_from_canonical(heading[start:stop].to(dtype))[:, :2, :2]  # [b, 2, 2]
        world_xy = torch.einsum("bij,xyj->bxyi", rot, lattice_xy) + r[:, None, None, :2]  # [b, L, L, 2]
        world_z = r[:, 2:3] + ticks[None, :]  # [b, L]
        origin = volumes.origins[vol].to(dtype)
        unit = volumes.units[vol].to(dtype)
        ixy = voxel_index(world_xy, origin[:, None, None, :2], unit[:, None, None, None])  # [b, L, L, 2]
        iz = voxel_index(world_z, origin[:, 2:3], unit[:, None])  # [b, L]
        solid = volumes.lattice_solid(vol, ixy, iz)  # [b, L, L, L], outside the volume = solid
        # each cell is the OR of its (m+1)^3 block of lattice points (blocks overlap by one)
        for axis in (1, 2, 3):
            solid = solid.unfold(axis, m + 1, m).any(dim=-1)
        out.append(solid.flatten(1))
    return torch.cat(out) if out else torch.zeros((0, cells**3), dtype=torch.bool, device=device)


def pack_occupancy(occupancy: torch.Tensor) -> np.ndarray:
    """``[B, 15625]`` bool -> ``[B, 1954]`` uint8 (numpy.packbits along the cell axis)."""
    return np.packbits(occupancy.cpu().numpy().astype(bool), axis=-1)


def unpack_occupancy(packed: torch.Tensor, num_cells: int = NUM_CELLS) -> torch.Tensor:
    """``[B, 1954]`` uint8 -> ``[B, 15625]`` bool, on packed's device (torch bit ops)."""
    return unpack_bits(packed, num_cells)
