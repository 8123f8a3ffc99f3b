"""Scene volumes: the store's voxel volumes (True = solid) and every lookup into them.

A scene volume of shape ``(X, Y, Z)``, origin ``o`` (m, world, the min corner of voxel 0) and
unit ``u`` (m, the voxel edge) covers ``o + [0, X u) x [0, Y u) x [0, Z u)``: voxel ``(i, j, k)``
spans ``o + [i, i + 1) u`` along x (and so on), its centre is ``o + (i + 0.5) u``. Point to voxel
is :func:`voxel_index` (``floor((p - o) / u)``, numpy or torch), the one definition the
voxelizer, the validator, canonical occupancy, the field and the losses use. **Everything
outside a volume is solid**: the edge of the known world is a wall (authors' code).

:class:`SceneVolumes` holds a batch of ``V`` volumes as the store keeps them, bit-packed
(``np.packbits`` of each C-order volume), which is also what the loader ships in its batches
(five tensors through shared memory). Lookups read forms prepared on first use and kept **on
the instance**, so every step of a rollout, the field, the losses and canonical occupancy
share one preparation per batch and it is freed with the batch:

* ``solid [N]`` bool and ``starts [V]`` int64: each volume unpacked, padded by one solid voxel
  on every side and concatenated; voxel ``(i, j, k)`` is padded voxel ``(i + 1, j + 1, k + 1)``.
  A lookup clamps any index onto that border (:func:`padded_index`), so outside reads solid
  without a bounds test;
* ``column_prefix [N]``: per padded voxel, the solid voxels at or below it in its z column
  (two lookups count a column's solid voxels in any band, :meth:`SceneVolumes.column_counts`);
* ``column_words [C, W]`` int64: each padded z column's solid flags as bits, 63 to a word
  (padded height ``p`` is bit ``p % 63`` of word ``p // 63``), so one lookup reads a whole
  column and an OR of words is the union of columns (canonical occupancy, :meth:`SceneVolumes.lattice_cells`);
* :meth:`SceneVolumes.of` ``(volumes, unit)``: the volumes coarsened to ``unit`` (what the
  field reads), one per factor set.
"""

from __future__ import annotations

import math

import numpy as np
import torch

_PACKED_FIELDS = ("bits", "offsets", "shapes", "origins", "units")


# --- voxel index maths (the one definition) -----------------------------------------------------


def grid_coordinates(points, origin, unit, by_reciprocal: bool = False):
    """``(points - origin) / unit``: positions in voxels (voxel ``i`` spans ``[i, i + 1)``).

    numpy arrays or torch tensors that broadcast (points ``[..., 3]`` m, origin ``[..., 3]`` m,
    unit m); computed in the inputs' precision. ``by_reciprocal``: multiply by ``1 / unit``
    instead (the voxelizer, float32): the two round differently for points on or within a
    float32 rounding of a voxel face, and the stored volumes were made this way, so rebuilding
    a store reproduces them bit for bit.
    """
    if by_reciprocal:
        return (points - origin) * (1.0 / unit)
    return (points - origin) / unit


def voxel_index(points, origin, unit, by_reciprocal: bool = False):
    """Voxel ``[..., 3]`` int64 holding each point: ``floor((points - origin) / unit)``, any range.

    numpy in, numpy out; torch in, torch out (as :func:`grid_coordinates`).
    """
    coordinates = grid_coordinates(points, origin, unit, by_reciprocal)
    if isinstance(coordinates, torch.Tensor):  # a new tensor: floored in place
        return coordinates.floor_().to(torch.int64)
    return np.floor(coordinates).astype(np.int64)


def clamped_voxel_index(points: torch.Tensor, origin, unit, high: int, dtype=torch.int32) -> torch.Tensor:
    """:func:`voxel_index` clamped into ``[-1, high]``, as ``dtype`` (torch): a point of any
    volume at most ``high`` voxels long gets its voxel, every other point the solid border a
    padded lookup would clamp it onto anyway (NaN too), and the indices fit in int32, which halves
    the memory traffic of the many-point lookups (canonical occupancy, the body's points)."""
    coordinates = grid_coordinates(points, origin, unit)
    # clamping onto the integers -1 and high commutes with floor: the same voxels as voxel_index
    return coordinates.nan_to_num_(nan=-1.0).clamp_(-1.0, float(high)).floor_().to(dtype)


def padded_strides(shapes: torch.Tensor) -> torch.Tensor:
    """Element strides ``[..., 3]`` int64 of the padded C-order volumes of unpadded ``shapes [..., 3]``."""
    padded = shapes + 2
    return torch.stack([padded[..., 1] * padded[..., 2], padded[..., 2], torch.ones_like(padded[..., 2])], dim=-1)


def padded_column(i: torch.Tensor, j: torch.Tensor, shapes: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """Flat index of the bottom (border) element of padded column ``(i, j)``; add a padded height.

    i, j int64 voxel indices in any range (clamped onto the solid border); shapes ``[..., 3]``
    (unpadded) and starts ``[...]`` of the volumes each index reads, broadcasting with ``i, j``.
    """
    stride = padded_strides(shapes)
    i, j = padded_ij(i, j, shapes)
    return i * stride[..., 0] + j * stride[..., 1] + starts


def padded_ij(i: torch.Tensor, j: torch.Tensor, shapes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Padded horizontal indices of voxel column ``(i, j)`` (any range, clamped onto the solid border)."""
    return (torch.minimum((i + 1).clamp(min=0), shapes[..., 0] + 1),
            torch.minimum((j + 1).clamp(min=0), shapes[..., 1] + 1))


def padded_height(k: torch.Tensor, height: torch.Tensor) -> torch.Tensor:
    """Padded height of voxel height ``k`` (any range, clamped onto the border) in columns of ``height`` voxels."""
    return torch.minimum((k + 1).clamp(min=0), height + 1)


def padded_index(ijk: torch.Tensor, shapes: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """Flat index ``[...]`` into the concatenated padded volumes of voxels ``ijk [..., 3]`` (any range).

    shapes ``[..., 3]`` (unpadded) and starts ``[...]`` broadcast with ``ijk``'s leading dims; an
    index outside its volume lands on the solid border.
    """
    column = padded_column(ijk[..., 0], ijk[..., 1], shapes, starts)
    return column + padded_height(ijk[..., 2], shapes[..., 2])


def unpack_bits(packed: torch.Tensor, count: int) -> torch.Tensor:
    """``[..., n]`` uint8 (``np.packbits`` order, most significant bit first) -> ``[..., count]`` bool."""
    shifts = torch.arange(7, -1, -1, dtype=torch.uint8, device=packed.device)
    return ((packed[..., :, None] >> shifts) & 1).flatten(-2)[..., :count].bool()


# --- the volumes --------------------------------------------------------------------------------


class SceneVolumes:
    """A batch of ``V`` scene volumes (True = solid), possibly of different shapes and units.

    As stored: ``bits [M]`` uint8, all volumes bit-packed and concatenated; ``offsets [V]``
    int64 byte offset of each; ``shapes [V, 3]`` int64; ``origins [V, 3]`` float64 (m, world,
    min corner of voxel 0); ``units [V]`` float64 (m). All on one device. Volumes coarsened by
    :meth:`of` have no packed form (``bits`` and ``offsets`` are None) and hold their padded
    dense form from the start.

    Prepared on first use and kept on the instance (see the module docstring): :attr:`solid`,
    :attr:`starts`, :attr:`column_prefix` and the coarsened volumes of :meth:`of`. Copies made
    by :meth:`to`, :meth:`pin_memory` or pickling carry the stored form only.
    """

    def __init__(self, bits: torch.Tensor | None, offsets: torch.Tensor | None, shapes: torch.Tensor,
                 origins: torch.Tensor, units: torch.Tensor) -> None:
        self.bits, self.offsets, self.shapes, self.origins, self.units = bits, offsets, shapes, origins, units
        self._solid: torch.Tensor | None = None
        self._starts: torch.Tensor | None = None
        self._prefix: torch.Tensor | None = None
        self._words: torch.Tensor | None = None
        self._lookups = 0  # lattice points looked up so far: lattice_cells builds column_words once they add up
        self._coarse: dict[tuple[int, ...], SceneVolumes] = {}

    # -- making and moving ----------------------------------------------------------------

    @classmethod
    def from_numpy(cls, bits: np.ndarray, offsets, shapes, origins, units, device=None) -> SceneVolumes:
        """From the store's columns: packed ``bits``, byte ``offsets [V]``, ``shapes [V, 3]``,
        ``origins [V, 3]`` (m), ``units [V]`` (m)."""
        def t(a, dtype):
            return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)

        return cls(t(bits, torch.uint8), t(offsets, torch.int64).reshape(-1), t(shapes, torch.int64).reshape(-1, 3),
                   t(origins, torch.float64).reshape(-1, 3), t(units, torch.float64).reshape(-1))

    @classmethod
    def from_dense(cls, volumes: list[np.ndarray], origins, units, device=None) -> SceneVolumes:
        """From boolean volumes ``[X, Y, Z]`` (True = solid), packed as the store packs them."""
        packed = [np.packbits(np.asarray(v, dtype=bool).reshape(-1)) for v in volumes]
        sizes = np.array([p.size for p in packed], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        return cls.from_numpy(np.concatenate(packed), offsets, [v.shape for v in volumes], origins, units, device)

    @classmethod
    def _padded(cls, solid: torch.Tensor, starts: torch.Tensor, shapes: torch.Tensor, origins: torch.Tensor,
                units: torch.Tensor) -> SceneVolumes:
        """Volumes given in their padded dense form only (coarsened volumes)."""
        volumes = cls(None, None, shapes, origins, units)
        volumes._solid, volumes._starts = solid, starts
        return volumes

    def _map(self, move) -> SceneVolumes:
        if self.bits is None:
            return SceneVolumes._padded(*(move(t) for t in (self._solid, self._starts, self.shapes, self.origins,
                                                             self.units)))
        return SceneVolumes(*(move(getattr(self, f)) for f in _PACKED_FIELDS))

    def to(self, device) -> SceneVolumes:
        """On ``device`` (this object, preparations included, when already there)."""
        if all(t.device == torch.device(device) for t in (self.shapes, self.origins, self.units)):
            return self
        return self._map(lambda t: t.to(device))

    def pin_memory(self) -> SceneVolumes:
        """Page-locked copy (``DataLoader(pin_memory=True)`` calls this on batch members)."""
        return self._map(lambda t: t.pin_memory())

    def __getstate__(self) -> dict:
        state = dict(self.__dict__, _prefix=None, _words=None, _coarse={})
        if self.bits is not None:  # the packed form is enough: leave the dense one out of the pickle
            state.update(_solid=None, _starts=None)
        return state

    def __len__(self) -> int:
        return int(self.shapes.shape[0])

    @property
    def device(self) -> torch.device:
        return self.shapes.device

    # -- prepared forms --------------------------------------------------------------------

    @property
    def solid(self) -> torch.Tensor:
        """``[N]`` bool: the volumes unpacked, padded by one solid voxel per side, concatenated."""
        if self._solid is None:
            self._unpack()
        return self._solid

    @property
    def starts(self) -> torch.Tensor:
        """``[V]`` int64: first element of each padded volume in :attr:`solid`."""
        if self._starts is None:
            self._unpack()
        return self._starts

    @property
    def column_prefix(self) -> torch.Tensor:
        """``[N]`` (uint8, or a wider integer for columns over 255 voxels), laid out as :attr:`solid`:
        per padded voxel, the solid voxels at or below it in its padded column."""
        if self._prefix is None:
            self._prefix = _column_prefix(self.solid, self.starts, self.shapes)
        return self._prefix

    @property
    def column_words(self) -> torch.Tensor:
        """``[C, W]`` int64: the padded z columns of all volumes as bits (module docstring).

        Column ``(i, j)`` (padded indices) of volume ``v`` is row ``column_starts[v] + i (Y + 2) + j``;
        ``W = ceil(max padded height / 63)``; bits above a column's padded height are 0.
        """
        if self._words is None:
            self._words, self._column_starts = _column_words(self.solid, self.starts, self.shapes)
        return self._words

    @property
    def column_starts(self) -> torch.Tensor:
        """``[V]`` int64: first row of each volume in :attr:`column_words`."""
        self.column_words
        return self._column_starts

    def _unpack(self) -> None:
        parts, starts, total = [], [], 0
        for v in range(len(self)):
            shape = [int(n) for n in self.shapes[v]]
            count = shape[0] * shape[1] * shape[2]
            start = int(self.offsets[v])
            volume = unpack_bits(self.bits[start:start + (count + 7) // 8], count).view(shape)
            padded = torch.nn.functional.pad(volume[None, None].to(torch.uint8), (1, 1, 1, 1, 1, 1), value=1)
            parts.append(padded.flatten().bool())
            starts.append(total)
            total += parts[-1].numel()
        empty = torch.zeros(0, dtype=torch.bool, device=self.device)
        self._solid = torch.cat(parts) if parts else empty
        self._starts = torch.tensor(starts, dtype=torch.int64, device=self.device)

    @classmethod
    def of(cls, volumes: SceneVolumes, unit: float = 0.0) -> SceneVolumes:
        """``volumes`` as seen at ``unit`` (m; 0 = each volume's own unit): coarsened, kept on ``volumes``.

        With ``unit > 0`` each volume of edge ``u`` is coarsened by the integer factor
        ``f = round(unit / u)`` (:func:`coarsen_volumes`; ``f <= 1``: unchanged), so its voxels
        are ``f u`` (``unit`` itself where it is a multiple of ``u``). Where no volume needs
        coarsening, ``volumes`` itself is returned; otherwise one coarsened object per factor
        set, made on first use and kept on ``volumes`` (the field reads it every rollout step).
        """
        if not isinstance(volumes, cls):
            raise TypeError(f"expected SceneVolumes, got {type(volumes).__name__}")
        factors = coarsening_factors(volumes.units, unit)
        if not any(f > 1 for f in factors):
            return volumes
        coarse = volumes._coarse.get(factors)
        if coarse is None:
            coarse = volumes._coarse[factors] = coarsen_volumes(volumes, factors)
        return coarse

    # -- lookups ---------------------------------------------------------------------------

    def voxel_index(self, volume_index: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Voxel ``[B, ..., 3]`` int64 (any range) holding world ``points [B, ..., 3]`` (m) of
        volumes ``volume_index [B]`` (float64, :func:`voxel_index`)."""
        lead = (-1,) + (1,) * (points.dim() - 2)
        origin = self.origins[volume_index].reshape(*lead, 3)
        unit = self.units[volume_index].reshape(*lead, 1)
        return voxel_index(points.detach().to(torch.float64), origin, unit)

    def voxel_centres(self, volume_index: torch.Tensor, ijk: torch.Tensor) -> torch.Tensor:
        """World centres ``[B, ..., 3]`` float64 (m) of voxels ``ijk [B, ..., 3]``."""
        lead = (-1,) + (1,) * (ijk.dim() - 2)
        origin = self.origins[volume_index].reshape(*lead, 3)
        unit = self.units[volume_index].reshape(*lead, 1)
        return origin + (ijk.to(torch.float64) + 0.5) * unit

    def padded_flat(self, volume_index: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Flat index ``[B, P]`` into :attr:`solid` of world ``points [B, P, 3]`` (m) of volumes
        ``volume_index [B]``: ``padded_index(self.voxel_index(...))`` (float64, the solid border
        outside), computed on x, y, z planes in int32 while the padded volumes fit (many points)."""
        planes = points.detach().transpose(1, 2).to(torch.float64).contiguous()  # [B, 3, P]
        origin, unit = self.origins[volume_index][:, :, None], self.units[volume_index][:, None, None]
        shapes, starts = self.shapes[volume_index], self.starts[volume_index]
        small = self.solid.numel() < 2**31
        dtype = torch.int32 if small else torch.int64
        ijk = clamped_voxel_index(planes, origin, unit, int(self.shapes.max()) if len(self) else 0, dtype)
        shapes = shapes.to(dtype)
        ijk = torch.minimum(ijk.add_(1).clamp_(min=0), shapes[:, :, None] + 1)  # padded, clamped onto the border
        stride = padded_strides(shapes)  # [B, 3]
        flat = (ijk[:, 0] * stride[:, 0:1]).add_(ijk[:, 1] * stride[:, 1:2]).add_(ijk[:, 2])
        return flat.add_(starts.to(dtype)[:, None])

    def solid_voxels(self, volume_index: torch.Tensor, ijk: torch.Tensor) -> torch.Tensor:
        """Solid flags ``[B, ...]`` of voxels ``ijk [B, ..., 3]`` (any range; outside = solid)."""
        lead = (-1,) + (1,) * (ijk.dim() - 2)
        shapes = self.shapes[volume_index].reshape(*lead, 3)
        return self.solid[padded_index(ijk, shapes, self.starts[volume_index].reshape(lead))]

    def solid_at(self, volume_index: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Solid flags ``[B, ...]`` at world ``points [B, ..., 3]`` (m; outside a volume = solid)."""
        return self.solid_voxels(volume_index, self.voxel_index(volume_index, points))

    def lattice_cells(self, volume_index: torch.Tensor, ixy: torch.Tensor, iz: torch.Tensor, m: int,
                      cells: int) -> torch.Tensor:
        """Cells ``[b, cells, cells, cells]`` bool of a separable test lattice: cell ``(i, j, k)`` is
        solid if any lattice voxel ``(ixy[a, c], iz[e])`` with ``a in [i m, i m + m]``, ``c in
        [j m, j m + m]``, ``e in [k m, k m + m]`` is (any index range; outside = solid).

        ``ixy [b, L, L, 2]`` horizontal voxel indices and ``iz [b, L]`` heights (``L = cells m +
        1``) of volumes ``volume_index [b]`` (canonical occupancy's test points). The heights of a
        cell are one mask of bits (one bit per lattice height, so a float rounding that makes two
        neighbouring heights skip a voxel skips it here too); the cell is solid iff the OR of its
        ``(m + 1)^2`` lattice columns has a solid bit under that mask. The same result as looking
        up all ``L^3`` points and OR-ing each cell's block, with ``L^2`` column lookups.

        Columns come from :attr:`column_words`, built for the whole batch once its lookups add up
        (:data:`BUILD_AFTER`); until then every lattice point is looked up in :attr:`solid`, so a
        volume read for one step (a dynamic scene at one time) never packs its columns.
        """
        shapes = self.shapes[volume_index]  # [b, 3]
        heights = padded_height(iz.long(), shapes[:, 2:3])  # [b, L] padded, on the border outside
        self._lookups += ixy.shape[0] * ixy.shape[1] * ixy.shape[2] * iz.shape[1]
        if self._words is None and self._lookups < BUILD_AFTER * self.solid.numel():
            i, j = padded_ij(ixy[..., 0].long(), ixy[..., 1].long(), shapes[:, None, None, :])
            return torch.cat([self._lattice_points(volume_index[a:a + POINT_CHUNK], i[a:a + POINT_CHUNK],
                                                   j[a:a + POINT_CHUNK], heights[a:a + POINT_CHUNK], m, cells)
                              for a in range(0, max(i.shape[0], 1), POINT_CHUNK)])  # an empty batch: one empty part
        words = self.column_words
        # int32 indices (canonical occupancy's clamped_voxel_index) stay int32 while the rows fit
        small = ixy.dtype == torch.int32 and words.shape[0] < 2**31
        ixy, shapes = (ixy, shapes.int()) if small else (ixy.long(), shapes)
        # padded_ij of both axes in one pass: clamped onto the solid border
        padded = torch.minimum((ixy + 1).clamp_(min=0), shapes[:, None, None, :2] + 1)  # [b, L, L, 2]
        i, j = padded[..., 0], padded[..., 1]
        rows = (i * (shapes[:, None, None, 1] + 2)).add_(j).add_(
            self.column_starts[volume_index].to(i.dtype)[:, None, None])
        union, width = words[rows], words.shape[1]  # [b, L, L, W]
        for axis in (1, 2):  # each cell's (m + 1) columns along x, then y (blocks share their ends)
            block = union.narrow(axis, 0, cells * m).unflatten(axis, (cells, m))  # [.., cells, m, ..]
            tail = union[(slice(None),) * axis + (slice(m, None, m),)]  # lattice (i + 1) m: the shared end
            union = _or_reduce(block, axis + 1) | tail  # [.., cells, ..]
        bits = _bit_band(heights, heights, width)  # [b, L, W] one bit per lattice height
        block = bits.narrow(1, 0, cells * m).unflatten(1, (cells, m))
        band = _or_reduce(block, 2) | bits[:, m::m]  # [b, cells, W]
        if width == 1:  # columns of up to 61 voxels (2.4 m at 4 cm): no reduction over words
            return (union[:, :, :, None, 0] & band[:, None, None, :, 0]) != 0
        hit = union[:, :, :, None, :] & band[:, None, None, :, :]  # [b, cells, cells, cells, W]
        return (hit != 0).any(dim=-1)

    def _lattice_points(self, volume_index: torch.Tensor, i: torch.Tensor, j: torch.Tensor,
                        heights: torch.Tensor, m: int, cells: int) -> torch.Tensor:
        """Cells ``[b, cells, cells, cells]`` by looking up every lattice point in :attr:`solid`
        (padded ``i, j [b, L, L]``, padded ``heights [b, L]``) and OR-ing each cell's block."""
        shapes = self.shapes[volume_index][:, None, None, :]
        column = self.starts[volume_index][:, None, None] + (i * (shapes[..., 1] + 2) + j) * (shapes[..., 2] + 2)
        block = self.solid[column[..., None] + heights[:, None, None, :]].view(torch.uint8)  # [b, L, L, L]
        for axis in (1, 2, 3):  # the OR of each (m+1)^3 block, as a max over uint8 (faster than bool any)
            block = block.unfold(axis, m + 1, m).amax(dim=-1)
        return block.view(torch.bool)

    def column_counts(self, volume_index: torch.Tensor, ixy: torch.Tensor, k_low: torch.Tensor,
                      k_high: torch.Tensor) -> torch.Tensor:
        """Solid voxels ``[B, C]`` int64 with ``k_low <= k <= k_high`` in columns ``ixy [B, C, 2]``.

        ``k_low``, ``k_high`` ``[B]`` int64 (any range; empty when ``k_high < k_low``); voxels
        outside the volume count as solid. Two prefix lookups per column.
        """
        shapes = self.shapes[volume_index]  # [B, 3]
        base = padded_column(ixy[..., 0], ixy[..., 1], shapes[:, None, :], self.starts[volume_index][:, None])
        height = shapes[:, 2] + 2  # padded column length
        low, high = k_low + 1, k_high + 2  # padded, high exclusive
        lo = torch.minimum(low.clamp(min=0), height)  # [B] within the padded column
        hi = torch.maximum(torch.minimum(high.clamp(min=0), height), lo)
        # solid voxels at padded heights [lo, hi) = prefix[hi - 1] - prefix[lo - 1] (prefix[-1] = 0)
        prefix = self.column_prefix
        top = prefix[base + (hi - 1).clamp(min=0)[:, None]].to(torch.int64)
        bottom = prefix[base + (lo - 1).clamp(min=0)[:, None]].to(torch.int64)
        inside = torch.where((hi > 0)[:, None], top, 0) - torch.where((lo > 0)[:, None], bottom, 0)
        beyond = (high - low).clamp(min=0) - (hi - lo)  # [B] band voxels above or below the volume
        return inside + beyond[:, None]


#: agents per batch of lattice_cells' point lookups: (cells m + 1)^3 int64 indices each (1 MB at m = 2)
POINT_CHUNK = 32
WORD_BITS = 63  # bits per column word: int64 without its sign bit, so words are plain non-negative sums
#: lattice_cells looks lattice points up one by one until they add up to BUILD_AFTER times the
#: batch's (padded) voxels, then builds column_words once and reads columns: building costs about
#: a pass over the volume, so a volume read for one step (a dynamic scene at one time) never pays
#: it and a static scene read every step pays it once
BUILD_AFTER = 2


def _column_words(solid: torch.Tensor, starts: torch.Tensor, shapes: torch.Tensor,
                  slab_voxels: int = 1 << 22) -> tuple[torch.Tensor, torch.Tensor]:
    """The padded columns of ``solid`` as int64 bit words (``SceneVolumes.column_words``) and each
    volume's first row; built in x slabs of about ``slab_voxels`` voxels to bound the temporaries."""
    padded = (shapes + 2).tolist()
    height = max((p[2] for p in padded), default=1)
    width = -(-height // WORD_BITS)
    rows = [p[0] * p[1] for p in padded]
    column_starts = torch.tensor([0] + rows[:-1], dtype=torch.int64, device=solid.device).cumsum(0)[:len(rows)]
    words = torch.zeros((sum(rows), width), dtype=torch.int64, device=solid.device)
    for v, (start, (px, py, pz)) in enumerate(zip(starts.tolist(), padded)):
        volume = solid[start:start + px * py * pz].view(px, py, pz)
        first = int(column_starts[v])
        step = max(1, slab_voxels // max(py * width * WORD_BITS, 1))
        for x in range(0, px, step):
            slab = volume[x:x + step]  # [s, py, pz]
            flags = torch.zeros((slab.shape[0] * py, width * WORD_BITS), dtype=torch.bool, device=solid.device)
            flags[:, :pz] = slab.reshape(-1, pz)
            words[first + x * py:first + (x + slab.shape[0]) * py] = _pack_words(flags, width)
    return words, column_starts


def _pack_words(flags: torch.Tensor, width: int) -> torch.Tensor:
    """``[n, width * 63]`` bool -> ``[n, width]`` int64 words (flag ``p`` is bit ``p % 63`` of word ``p // 63``)."""
    weights = torch.ones(WORD_BITS, dtype=torch.int64, device=flags.device) << torch.arange(
        WORD_BITS, dtype=torch.int64, device=flags.device)
    return (flags.view(-1, width, WORD_BITS).to(torch.int64) * weights).sum(-1)


def _or_reduce(words: torch.Tensor, dim: int) -> torch.Tensor:
    """Bitwise OR of integer ``words`` along ``dim`` (torch has no OR reduction)."""
    out = words.select(dim, 0)
    for k in range(1, words.shape[dim]):
        out = out | words.select(dim, k)
    return out


def _bit_band(low: torch.Tensor, high: torch.Tensor, width: int) -> torch.Tensor:
    """Words ``[..., width]`` int64 with bits ``low .. high`` (inclusive, ``[...]`` int64) set, 63 bits a word."""
    first = torch.arange(width, dtype=torch.int64, device=low.device) * WORD_BITS  # [W]
    a = (low[..., None] - first).clamp(0, WORD_BITS)  # first bit in each word
    e = (high[..., None] + 1 - first).clamp(0, WORD_BITS)  # one past the last bit
    below = torch.tensor([(1 << n) - 1 for n in range(WORD_BITS + 1)], dtype=torch.int64, device=low.device)
    return below[e] & ~below[a]


def _column_prefix(solid: torch.Tensor, starts: torch.Tensor, shapes: torch.Tensor) -> torch.Tensor:
    """Per padded voxel, the solid voxels at or below it in its padded column (a cumulative sum along z)."""
    height = int(shapes[:, 2].max()) + 2 if shapes.numel() else 1  # longest padded column
    dtype = torch.uint8 if height <= 255 else torch.int16 if height <= 32767 else torch.int32
    prefix = torch.empty(solid.shape, dtype=dtype, device=solid.device)
    cells = solid.view(torch.uint8) if dtype == torch.uint8 else solid
    for start, shape in zip(starts.tolist(), (shapes + 2).tolist()):
        count = shape[0] * shape[1] * shape[2]
        torch.cumsum(cells[start:start + count].view(-1, shape[2]), dim=1, dtype=dtype,
                     out=prefix[start:start + count].view(-1, shape[2]))
    return prefix


# --- coarsening ---------------------------------------------------------------------------------


def coarsening_factors(units: torch.Tensor, unit: float) -> tuple[int, ...]:
    """Per volume of edge ``units [V]`` (m), the integer factor ``round(unit / u)`` (at least 1; all 1 for ``unit = 0``)."""
    if not unit or unit <= 0:
        return (1,) * int(units.numel())
    return tuple(max(1, math.floor(unit / u + 0.5)) for u in units.tolist())


def coarsen_volumes(volumes: SceneVolumes, factors: tuple[int, ...] | list[int]) -> SceneVolumes:
    """The volumes coarsened by an integer factor each: a coarse voxel is solid only where all its voxels are.

    Volume ``v`` of shape ``(X, Y, Z)``, edge ``u`` and origin ``o`` becomes
    ``ceil((X, Y, Z) / f)`` voxels of edge ``f u``, same origin: coarse voxel ``(I, J, K)`` is the
    block of voxels ``f I .. f I + f - 1`` (and so on), anchored at voxel ``(0, 0, 0)``, and it is
    **free if any of its voxels is free** (solid = AND over the block), as the authors' 8 cm
    grid would see a 4 cm scene. The last block along an axis may stick out of the volume
    (``X`` not a multiple of ``f``); its missing voxels count as solid for the AND, i.e. it is
    solid only where its existing voxels all are (so a coarse voxel extends the free space of
    the volume's last voxels up to ``f - 1`` voxels past its edge, which outside the volume
    would otherwise count as solid). ``f = 1`` keeps a volume as it is. Vectorised: per
    volume and axis, ``f`` strided gathers and ANDs (no loop over voxels). The result holds
    the padded dense form only.
    """
    factors = [int(f) for f in factors]
    fine_solid = volumes.solid
    device = fine_solid.device
    fine = volumes.shapes.tolist()
    coarse = [[-(-n // f) for n in shape] for shape, f in zip(fine, factors)]  # ceil
    sizes = [(a + 2) * (b + 2) * (c + 2) for a, b, c in coarse]
    starts = [0]
    for size in sizes[:-1]:
        starts.append(starts[-1] + size)
    solid = torch.ones(sum(sizes), dtype=torch.bool, device=device)
    for v, (f, start, (x, y, z), (cx, cy, cz)) in enumerate(zip(factors, volumes.starts.tolist(), fine, coarse)):
        source = fine_solid[start:start + (x + 2) * (y + 2) * (z + 2)].view(x + 2, y + 2, z + 2)
        target = solid[starts[v]:starts[v] + sizes[v]].view(cx + 2, cy + 2, cz + 2)[1:-1, 1:-1, 1:-1]
        if f == 1:
            target.copy_(source[1:-1, 1:-1, 1:-1])
            continue
        # AND of the f voxels of each block, one axis at a time (strided gathers of the padded
        # volume, padded index 1 + i for voxel i): past the last voxel the solid border (clamped
        # index) stands in for the missing voxels, so the tail block is the AND of those it has
        out = source
        for axis, (n, c) in enumerate(((x, cx), (y, cy), (z, cz))):
            part = None
            for k in range(f):
                if f * c + k - f + 1 <= n + 1:  # the last block's voxel k lies in the padded volume: a view
                    picked = out.narrow(axis, 1 + k, f * (c - 1) + 1)[(slice(None),) * axis + (slice(None, None, f),)]
                else:
                    picked = out.index_select(axis, (1 + k + f * torch.arange(c, device=device)).clamp(max=n + 1))
                part = picked.clone() if part is None else part.logical_and_(picked)
            out = part
        target.copy_(out)
    units = volumes.units * torch.tensor(factors, dtype=volumes.units.dtype, device=volumes.units.device)
    shapes = torch.tensor(coarse, dtype=torch.int64, device=volumes.shapes.device).reshape(-1, 3)
    return SceneVolumes._padded(solid, torch.tensor(starts, dtype=torch.int64, device=device)[:len(sizes)], shapes,
                                volumes.origins, units)
