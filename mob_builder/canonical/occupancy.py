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

Scene volumes are read **packed** (the store's bit layout, ``np.packbits`` of the C-order
volume), from a :class:`PackedVolumes` batch: one concatenated byte tensor plus per-volume
offsets, shapes, origins and units. The same function serves the windows build (CPU), the
training rollouts (GPU, volumes shipped packed by the loader) and inference.

Cell ``(i, j, k)`` is bit ``(i * 25 + j) * 25 + k`` of the flattened grid (i along x/right,
j along y/forward, k along z/up); 15,625 bits pack into 1,954 bytes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from mob_builder.canonical.features import world_from_canonical

CELLS = 25
CELL_SIZE = 0.08
FORWARD_SHIFT_CELLS = CELLS / 4
NUM_CELLS = CELLS**3
PACKED_BYTES = (NUM_CELLS + 7) // 8  # 1954


@dataclass
class PackedVolumes:
    """A batch of bit-packed scene volumes (True = solid), possibly of different shapes/units.

    bits: ``[M]`` uint8, all volumes concatenated; offsets ``[V]`` int64 byte offsets;
    shapes ``[V, 3]`` int64; origins ``[V, 3]`` float (m, min corner of voxel 0); units ``[V]`` (m).
    """

    bits: torch.Tensor
    offsets: torch.Tensor
    shapes: torch.Tensor
    origins: torch.Tensor
    units: torch.Tensor

    @classmethod
    def from_numpy(cls, bits: np.ndarray, offsets, shapes, origins, units, device=None) -> PackedVolumes:
        def t(a, dtype):
            return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)

        return cls(t(bits, torch.uint8), t(offsets, torch.int64).reshape(-1), t(shapes, torch.int64).reshape(-1, 3),
                   t(origins, torch.float64).reshape(-1, 3), t(units, torch.float64).reshape(-1))

    @classmethod
    def from_dense(cls, volumes: list[np.ndarray], origins, units, device=None) -> PackedVolumes:
        packed = [np.packbits(np.asarray(v, dtype=bool).reshape(-1)) for v in volumes]
        sizes = np.array([p.size for p in packed], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        return cls.from_numpy(np.concatenate(packed), offsets, [v.shape for v in volumes], origins, units, device)

    def to(self, device) -> PackedVolumes:
        return PackedVolumes(*(getattr(self, f).to(device) for f in ("bits", "offsets", "shapes", "origins", "units")))

    def pin_memory(self) -> PackedVolumes:
        """Page-locked copy (``DataLoader(pin_memory=True)`` calls this on batch members)."""
        return PackedVolumes(*(getattr(self, f).pin_memory() for f in ("bits", "offsets", "shapes", "origins", "units")))

    def lookup(self, volume: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
        """Solid bit of voxel ``flat`` (C-order index) of volume ``volume`` (broadcast)."""
        byte = self.bits[self.offsets[volume] + (flat >> 3)]
        mask = torch.bitwise_right_shift(torch.tensor(128, dtype=torch.uint8, device=byte.device),
                                         (flat & 7).to(torch.uint8))
        return (byte & mask) != 0

    def unpacked(self) -> DenseVolumes:
        """The same volumes unpacked, each with a one-voxel solid border (faster lookups on CPU)."""
        parts, starts, total = [], [], 0
        shifts = torch.arange(7, -1, -1, dtype=torch.uint8, device=self.bits.device)
        for v in range(self.offsets.shape[0]):
            shape = [int(n) for n in self.shapes[v]]
            count = shape[0] * shape[1] * shape[2]
            packed = self.bits[int(self.offsets[v]): int(self.offsets[v]) + (count + 7) // 8]
            volume = ((packed[:, None] >> shifts) & 1).flatten()[:count].bool().view(shape)
            padded = torch.nn.functional.pad(volume[None, None].to(torch.uint8), (1, 1, 1, 1, 1, 1), value=1)
            parts.append(padded.flatten().bool())
            starts.append(total)
            total += parts[-1].numel()
        return DenseVolumes(torch.cat(parts), torch.tensor(starts, dtype=torch.int64, device=self.bits.device),
                            self.shapes, self.origins, self.units)

    def lattice_solid(self, vol: torch.Tensor, ixy: torch.Tensor, iz: torch.Tensor) -> torch.Tensor:
        """Solid flags ``[b, L, L, L]`` at voxel indices ``ixy [b, L, L, 2]``, ``iz [b, L]`` (any range)."""
        shape = self.shapes[vol]
        in_xy = ((ixy >= 0) & (ixy < shape[:, None, None, :2])).all(dim=-1)  # [b, L, L]
        in_z = (iz >= 0) & (iz < shape[:, 2:3])  # [b, L]
        ixy = torch.minimum(ixy.clamp(min=0), shape[:, None, None, :2] - 1)
        iz = torch.minimum(iz.clamp(min=0), shape[:, 2:3] - 1)
        column = (ixy[..., 0] * shape[:, 1, None, None] + ixy[..., 1]) * shape[:, 2, None, None]
        flat = column[..., None] + iz[:, None, None, :]
        return self.lookup(vol[:, None, None, None], flat) | ~(in_xy[..., None] & in_z[:, None, None, :])


@dataclass
class DenseVolumes:
    """:class:`PackedVolumes` unpacked and padded by one solid voxel on every side:
    ``solid [N]`` bool, ``starts [V]`` offset of each padded volume; shapes are unpadded."""

    solid: torch.Tensor
    starts: torch.Tensor
    shapes: torch.Tensor
    origins: torch.Tensor
    units: torch.Tensor

    def lattice_solid(self, vol: torch.Tensor, ixy: torch.Tensor, iz: torch.Tensor) -> torch.Tensor:
        """As :meth:`PackedVolumes.lattice_solid`: out-of-volume indices land on the solid border."""
        shape = self.shapes[vol] + 2
        ixy = torch.minimum(ixy.clamp(min=-1) + 1, shape[:, None, None, :2] - 1)
        iz = torch.minimum(iz.clamp(min=-1) + 1, shape[:, 2:3] - 1)
        column = (ixy[..., 0] * shape[:, 1, None, None] + ixy[..., 1]) * shape[:, 2, None, None] + self.starts[vol][:, None, None]
        return self.solid[column[..., None] + iz[:, None, None, :]]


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


def canonical_occupancy(volumes: PackedVolumes | DenseVolumes, volume_index: torch.Tensor, root: torch.Tensor,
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
        ixy = torch.floor((world_xy - origin[:, None, None, :2]) / unit[:, None, None, None]).to(torch.int64)
        iz = torch.floor((world_z - origin[:, 2:3]) / unit[:, None]).to(torch.int64)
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
    shifts = torch.arange(7, -1, -1, device=packed.device, dtype=torch.uint8)
    bits = (packed[..., :, None] >> shifts) & 1
    return bits.flatten(-2)[..., :num_cells].bool()
