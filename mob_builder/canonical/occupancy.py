"""Canonical occupancy (paper section 3.3): the scene around the body as the controller sees it.

A cubic grid of ``cells = 25`` cells of ``cell_size = 0.08`` m (a 2 m cube), axis-aligned with
the canonical frame (x right, y forward, z up), centred at the root (height included) and
shifted ``cells / 4`` cells (0.5 m) forward. A cell is **occupied** when it intersects solid
scene: we test a lattice of ``(m + 1)^3`` points spanning the closed cell, corners included,
spaced ``cell_size / m`` with ``m = ceil(cell_size / unit)`` (27 points at a 4 cm scene unit;
neighbouring cells share their boundary points). The lattice is separable (the canonical frame
only turns about z), so it is read as ``(25 m + 1)^2`` z columns of bits, one lookup each: a
cell is solid iff the OR of its ``(m + 1)^2`` columns has a solid bit between its lowest and
highest test heights (:meth:`~mob_builder.canonical.volumes.SceneVolumes.lattice_cells`).
Points no further apart than a scene voxel mean every voxel that meets an axis-aligned cell
holds one of them, so the test is exact for headings that are multiples of 90 degrees; it
never marks a cell that touches no solid voxel, and at other headings it misses voxels that
touch a cell only in a sliver at its rotated corners (tested against an exact separating-axis
reference: 99.3-99.9 % of cells agree on real MOB volumes). Points outside the scene volume count as
solid (authors' code), so the edge of the known world is a wall.

That is ``rule="intersect"`` (the paper's wording, our default). ``rule="centre"`` is the
authors' code: one lookup per cell at its centre, in the scene coarsened to the cell size (8 cm:
a coarse voxel is free if any of its voxels is, as the authors voxelize their scenes at 8 cm),
with the authors' forward shift of ``(cells - 1) / 4`` cells (6). Training and inference pass the
model's ``config.model.occupancy_rule``. :func:`height_dropout` is the authors' training-time
augmentation of the input grid (``DROP_VOX``).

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
from mob_builder.canonical.volumes import SceneVolumes, clamped_voxel_index, unpack_bits, voxel_index
from mob_builder.conventions import BODY_JOINT_NAMES

CELLS = 25
CELL_SIZE = 0.08
FORWARD_SHIFT_CELLS = CELLS / 4
NUM_CELLS = CELLS**3
PACKED_BYTES = (NUM_CELLS + 7) // 8  # 1954
#: how a cell is marked solid: "intersect" (paper, default) or "centre" (authors' code)
OCCUPANCY_RULES = ("intersect", "centre")
_FEET = [BODY_JOINT_NAMES.index("left_foot"), BODY_JOINT_NAMES.index("right_foot")]


def cell_centres(cells: int = CELLS, cell_size: float = CELL_SIZE, dtype=torch.float32, device=None,
                 rule: str = "intersect") -> torch.Tensor:
    """Cell centres in the canonical frame, relative to the root: ``[cells^3, 3]`` metres, in
    bit order (cell ``(i, j, k)`` is row ``(i * cells + j) * cells + k``); shifted forward by
    ``cells / 4`` cells (``rule="intersect"``) or the authors' ``(cells - 1) / 4`` (``"centre"``)."""
    ticks = (torch.arange(cells, dtype=dtype, device=device) - (cells - 1) / 2) * cell_size
    grid = torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), dim=-1).reshape(-1, 3)
    grid[:, 1] += _forward_shift(cells, rule) * cell_size
    return grid


def _forward_shift(cells: int, rule: str) -> float:
    """Cells the grid is shifted toward the facing direction under ``rule``."""
    if rule not in OCCUPANCY_RULES:
        raise ValueError(f"occupancy rule must be one of {', '.join(OCCUPANCY_RULES)}, got {rule!r}")
    return FORWARD_SHIFT_CELLS * cells / CELLS if rule == "intersect" else (cells - 1) / 4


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
                        chunk: int = 32, *, rule: str = "intersect") -> torch.Tensor:
    """Occupancy ``[B, cells^3]`` bool of the canonical grids of ``B`` poses.

    volume_index ``[B]``: which volume of ``volumes`` each pose stands in; root ``[B, 3]``:
    world pelvis position (m); heading ``[B]``: canonical heading (rad); rule: one of
    :data:`OCCUPANCY_RULES` (module docstring; pass ``config.model.occupancy_rule``).

    ``"intersect"``: all scene volumes of one call must share one unit (the test lattice
    depends on it). The test points of all cells form one lattice of ``(cells * m + 1)^3``
    points (neighbouring cells share their faces); each cell is the OR of its ``(m+1)^3``
    block, read column by column (module docstring). ``"centre"``: one lookup per cell centre in the
    volumes coarsened to ``cell_size`` (kept on ``volumes``, shared with the field at 8 cm).
    """
    _forward_shift(cells, rule)  # names an unknown rule
    if rule == "centre":
        return _centre_occupancy(volumes, volume_index, root, heading, cells, cell_size, chunk)
    units = torch.unique(volumes.units[volume_index])
    if units.numel() != 1:
        raise ValueError("canonical_occupancy: volumes of one call must share a unit")
    device = root.device
    dtype = torch.float64 if root.dtype == torch.float64 else torch.float32
    ticks, m = lattice_ticks(float(units[0]), cells, cell_size, dtype, device)
    shift = FORWARD_SHIFT_CELLS * cell_size * (cells / CELLS)
    gx, gy = torch.meshgrid(ticks, ticks + shift, indexing="ij")  # canonical x (right), y (forward)
    lattice_xy = torch.stack([gx, gy], dim=-1)  # [L, L, 2]
    high = int(volumes.shapes[:, :2].max()) if len(volumes) else 0  # longest volume side (voxels)
    out = []
    for start in range(0, root.shape[0], chunk):
        stop = start + chunk
        vol = volume_index[start:stop]
        r = root[start:stop].to(dtype)
        rot = world_from_canonical(heading[start:stop].to(dtype))[:, :2, :2]  # [b, 2, 2]
        # [b, L, L, 2] laid out as [b, 2, L, L]: x and y planes, so that every elementwise op
        # below broadcasts along contiguous memory (an inner dim of 2 is several times slower)
        world_xy = (torch.einsum("bij,xyj->bixy", rot, lattice_xy) + r[:, :2, None, None]).permute(0, 2, 3, 1)
        world_z = r[:, 2:3] + ticks[None, :]  # [b, L]
        origin = volumes.origins[vol].to(dtype)
        unit = volumes.units[vol].to(dtype)
        ixy = clamped_voxel_index(world_xy, origin[:, None, None, :2], unit[:, None, None, None], high)  # [b, L, L, 2]
        iz = voxel_index(world_z, origin[:, 2:3], unit[:, None])  # [b, L]
        block = volumes.lattice_cells(vol, ixy, iz, m, cells)  # [b, cells, cells, cells]
        out.append(block.flatten(1))
    return torch.cat(out) if out else torch.zeros((0, cells**3), dtype=torch.bool, device=device)


def _centre_occupancy(volumes: SceneVolumes, volume_index: torch.Tensor, root: torch.Tensor, heading: torch.Tensor,
                      cells: int, cell_size: float, chunk: int) -> torch.Tensor:
    """The authors' rule (``rule="centre"`` of :func:`canonical_occupancy`)."""
    coarse = SceneVolumes.of(volumes, cell_size)
    dtype = torch.float64 if root.dtype == torch.float64 else torch.float32
    centres = cell_centres(cells, cell_size, dtype, root.device, rule="centre")  # [C, 3]
    out = []
    for start in range(0, root.shape[0], chunk * 4):  # 4x the lattice's chunk: 15,625 points per pose
        stop = start + chunk * 4
        rot = world_from_canonical(heading[start:stop].to(dtype))  # [b, 3, 3]
        world = torch.einsum("bij,cj->bci", rot, centres) + root[start:stop, None, :].to(dtype)  # [b, C, 3]
        out.append(coarse.solid_at(volume_index[start:stop], world))
    return torch.cat(out) if out else torch.zeros((0, cells**3), dtype=torch.bool, device=root.device)


def height_dropout(occupancy: torch.Tensor, joints: torch.Tensor, draw: torch.Tensor, cells: int = CELLS,
                   cell_size: float = CELL_SIZE) -> torch.Tensor:
    """The authors' ``DROP_VOX``: occupancy ``[B, cells^3]`` with every cell whose centre is higher
    than ``foot + draw * (top - foot)`` cleared (free).

    joints ``[B, 22, 3]`` (m) of each pose in its canonical frame (z = height above the floor,
    root first); ``foot`` is the higher of the two foot joints, ``top`` the highest joint;
    draw ``[B]`` uniform in [0, 1). Cell heights do not depend on the heading or the rule.
    """
    z = joints[..., 2]
    foot = z[:, _FEET].amax(-1)  # [B]
    bound = foot + draw.to(z.dtype) * (z.amax(-1) - foot)  # [B]
    centre_z = cell_centres(cells, cell_size, z.dtype, z.device)[:, 2]  # [C]
    return occupancy & ~(z[:, 0, None] + centre_z > bound[:, None])


def pack_occupancy(occupancy: torch.Tensor) -> np.ndarray:
    """``[B, 15625]`` bool -> ``[B, 1954]`` uint8 (numpy.packbits along the cell axis)."""
    return np.packbits(occupancy.cpu().numpy().astype(bool), axis=-1)


def unpack_occupancy(packed: torch.Tensor, num_cells: int = NUM_CELLS) -> torch.Tensor:
    """``[B, 1954]`` uint8 -> ``[B, 15625]`` bool, on packed's device (torch bit ops)."""
    return unpack_bits(packed, num_cells)
