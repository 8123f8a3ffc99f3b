"""Field regulation (paper section 3.4, "Occupancy Field"), batched and differentiable.

The paper corrects a predicted joint velocity ``dp_j`` moving toward occupied voxel centres
``P_i`` (``v_ij = P_i - p_j``) by::

    dp_j += sum_i -k * r_i * max(0, 1 / (|v_ij|_a - gamma) - b),   r_i = dp_j * max(0, cos(dp_j, v_ij))

Positions and velocities are in the **canonical frame of the current step t** (x right, y
forward, z up, metres, origin at the root's floor point); velocities are **per-step
displacements** (metres per 0.1 s controller step, i.e. ``0.1 *`` the m/s velocities of the
feature layout). The correction is homogeneous of degree 1 in ``dp`` (doubling ``dp`` doubles
the correction and the cap), so the choice of unit only matters for the ``|dp|^2`` term of
the field loss.

**Occupied voxels are scene voxels at the authors' 8 cm**: the batch's ``volumes``
(:class:`~mob_builder.canonical.occupancy.PackedVolumes`, the fine scene volume of each
sequence, 4 cm in MOB, True = solid; outside the volume counts as solid) coarsened to
``field_unit`` (``ModelConfig.field_unit``, default 0.08 m; 0 = as they are) by the integer
factor ``round(field_unit / unit)`` per volume, a coarse voxel **solid only where all its
voxels are** (free if any is; :func:`coarsen_volumes`, same origin, blocks anchored at voxel
0), read through :class:`SceneVolumes` (prepared once per batch and unit). The authors' code
ran the field on an 8 cm global grid; the fine 4 cm scene is tighter than what it saw (see
"On ground truth"). The penetration loss (``hoi_controller.losses``) keeps reading the fine
volumes. The 25^3 canonical grid (8 cm cells, a cell is occupied when it merely *intersects*
solid scene) is far too conservative: MOB scenes are tight (solid is everywhere the body never
went), and on ground-truth motion that grid put most limb joints in "occupied" cells and made
the field remove most of the root motion.

Interpretation, with the authors' public code (Motion-Occupancy-Base, ``utils/occu.py``,
``models/ctrl_transf.py``) filling what the paper leaves open; every constant is in
:class:`FieldConstants`:

* ``P_i``: centres of the solid scene voxels in a **band** of heights from the higher foot
  (at least 0.1 m) to 0.9 m above it, so the floor under the feet and overhangs above the
  head do not brake walking.
* **Horizontal only**: ``v_ij`` and ``dp`` have their z dropped; the correction is horizontal.
* ``|v|_a - gamma`` is the authors' ``(|v| - gamma + 1e-4)^a`` with ``a = 0.85``: the paper's
  "a-norm" is an exponent on the Euclidean distance minus the offset. Voxels closer than
  ``gamma = 0.15 m`` (about half a body width) are ignored "for stability"; with ``b = 1.6``
  the field vanishes beyond ``gamma + b^(-1/a) = 0.725 m``.
* ``r_i``: by default the **projection** of ``dp`` on ``v_ij`` when moving toward the voxel
  (authors' code), so each voxel removes only (part of) the velocity's component toward it
  and sliding past an obstacle is braked far less than walking into it;
  ``direction="velocity"`` reads the paper literally (``r_i = dp * cos``: the whole velocity
  is scaled down, its direction kept).
* ``k = 2`` and an overall scale ``6 / 15625`` (authors' ``ALPHA_COEFF / grid cells``). The
  authors count 8 cm cells; a scene voxel of edge ``unit`` therefore counts
  ``(unit / 0.08)^3`` cells (1/8 at 4 cm), so a solid region brakes as strongly as the same
  region of 8 cm cells would (:func:`voxel_weight`).
* **Cap**: the correction is at most ``1.05 x`` the projection of ``dp`` on the correction's
  direction (authors' ``CLIP_COEFF``), and never so large that the velocity reverses: where
  the 5 % overshoot would make ``(dp + dp_field) . dp < 0`` (a head-on approach) it is cut so
  that the joint stops instead. The field therefore only ever brakes.
* Which joint: the authors regulate the **root** displacement, seen from a point at the
  feet's horizontal centre (the **anchor**; band from the higher foot), and move the
  predicted next pose rigidly with it; :func:`regulate` does the same.
  :func:`field_correction` itself takes any number of joints ``J``.

Columns (efficiency). Only horizontal offsets matter, so the solid in-band voxels are counted
per vertical **column** of the scene volume: the ``C = 288`` voxel columns (at 8 cm; 1,080
at 4 cm, :func:`column_window`) around the column under the anchor that can reach the field's
annulus, whose exact centres are taken into the canonical frame of step t (:func:`band_columns`);
columns outside ``gamma < distance <= 0.725 m`` get zero weight. So ``P_i`` are exactly the
scene's voxel centres (a brute-force sum over every solid voxel agrees to float precision,
tested). Counts come from a prefix sum along z of the padded dense volumes (two lookups per
column, whatever the band height), so :func:`regulate` costs ``O(B * C)`` lookups and
elementwise work. On 2 CPU cores, B = 256 of the demo corpus (48 volumes, 20 M voxels at
4 cm): preparing the fine volumes about 35-40 ms (:meth:`SceneVolumes.of`, shared with the
penetration loss), coarsening them to 8 cm and its prefix sums about 7 ms more (2.6 M
voxels), both cached per batch object; then :func:`regulate` about 3 ms at 8 cm (10 ms at
4 cm).

On ground truth. MOB scenes are the complement of the swept body, so in the band a walk's
corridor is free only about 0.15-0.3 m either side of the feet, inside the field's reach.
At 4 cm the authors' constants therefore brake ground-truth walking: about 20 % (test-factory walks)
to 34 % (demo walks) mid-clip (a straight corridor of half-width 0.2 m alone removes 15 %),
and up to 100 % over the last half metre of a clip, where the motion ends against solid.
Demo corpus (24 clips, mirrored, 7,888 steps) at 4 cm (``field_unit = 0``): 36.9 % of the
root motion overall, 35.2 % for walks; at the default 8 cm (the same scenes coarsened, a cell
free if any of its voxels is) 16.8 % overall, 14.7 % for walks; with the 25^3 canonical grid
it was about 78 %. The test-factory walks (2 s clips, so the braked last half metre weighs
more): 41 % at 4 cm, 32 % at 8 cm (20 % and 12 % over the first second).
"""

from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass

import torch

from mob_builder.canonical.occupancy import (
    CELL_SIZE,
    NUM_CELLS,
    DenseVolumes,
    PackedVolumes,
)
from mob_builder.conventions import BODY_JOINT_NAMES
from mob_builder.canonical.features import (
    STATE_LAYOUT,
    STEP_SECONDS,
    TARGET_LAYOUT,
    world_from_canonical,
)

FIELD_UNIT = CELL_SIZE  # m: the scene unit the field sees by default (the authors' 8 cm grid)
BAND_TOLERANCE = 1e-6  # m: voxel centres this close outside the band's edges count as in it
_FEET = [BODY_JOINT_NAMES.index("left_foot") - 1, BODY_JOINT_NAMES.index("right_foot") - 1]  # rows of joint_positions


# --- scene volumes prepared for lookups -----------------------------------------------------------


@dataclass
class SceneVolumes:
    """Scene volumes (True = solid) prepared for point and column lookups, on one device.

    solid ``[N]`` bool: the volumes unpacked, each padded by one solid voxel on every side and
    concatenated (as :class:`~mob_builder.canonical.occupancy.DenseVolumes`); column_prefix
    ``[N]`` (uint8, or a wider integer for columns over 255 voxels): the same layout holding,
    per voxel, the solid voxels at or below it in its padded column; starts ``[V]`` int64:
    first element of each padded volume; shapes ``[V, 3]`` int64 (unpadded); origins
    ``[V, 3]`` float64 (m, min corner of voxel 0); units ``[V]`` float64 (m).

    Everything outside a volume is solid (the edge of the known world is a wall). Make one
    with :meth:`of`, as they are or coarsened to a unit (what the field reads); preparing costs
    one unpack and one cumulative sum along z over the batch's volumes (about 35 ms for 20 M
    voxels on 2 CPU cores; coarsening to 8 cm about 7 ms more), and :meth:`of` keeps the last
    few prepared batches, so the ``K + 1`` steps of a rollout share one preparation.
    """

    solid: torch.Tensor
    column_prefix: torch.Tensor
    starts: torch.Tensor
    shapes: torch.Tensor
    origins: torch.Tensor
    units: torch.Tensor

    @classmethod
    def of(cls, volumes: PackedVolumes | DenseVolumes | SceneVolumes, unit: float = 0.0) -> SceneVolumes:
        """``volumes`` prepared, coarsened to ``unit`` (m; 0 = each volume's own unit; cached per object).

        With ``unit > 0`` each volume of edge ``u`` is coarsened by the integer factor
        ``f = round(unit / u)`` (:func:`coarsen_volumes`; ``f <= 1``: unchanged), so its voxels
        are ``f u`` (``unit`` itself where it is a multiple of ``u``). Preparations are cached
        per ``(volumes object, factors)``: the fine one (all factors 1, what the penetration loss
        reads) and the coarse one (what the field reads) are made once per batch, and a
        :class:`SceneVolumes` that needs no coarsening is returned as is.
        """
        if not isinstance(volumes, (PackedVolumes, DenseVolumes, SceneVolumes)):
            raise TypeError(f"expected PackedVolumes, DenseVolumes or SceneVolumes, got {type(volumes).__name__}")
        factors = coarsening_factors(volumes.units, unit)
        coarse = any(f > 1 for f in factors)
        if isinstance(volumes, SceneVolumes) and not coarse:
            return volumes
        key = (id(volumes), factors if coarse else ())
        hit = _PREPARED.get(key)
        if hit is not None and hit[0]() is volumes:
            return hit[1]
        if coarse:
            prepared = cls._prepare(coarsen_volumes(cls.of(volumes), factors))
        else:
            prepared = cls._prepare(volumes.unpacked() if isinstance(volumes, PackedVolumes) else volumes)
        while len(_PREPARED) >= _CACHE_SIZE:
            _PREPARED.pop(next(iter(_PREPARED)))
        try:  # dropped when the batch's volumes are
            _PREPARED[key] = (weakref.ref(volumes, lambda _, key=key: _PREPARED.pop(key, None)), prepared)
        except TypeError:  # not weak-referenceable: no caching
            pass
        return prepared

    @classmethod
    def _prepare(cls, dense: DenseVolumes) -> SceneVolumes:
        """Padded dense volumes plus the prefix sums of their columns."""
        height = int(dense.shapes[:, 2].max()) + 2 if dense.shapes.numel() else 1  # longest padded column
        dtype = torch.uint8 if height <= 255 else torch.int16 if height <= 32767 else torch.int32
        prefix = torch.empty(dense.solid.shape, dtype=dtype, device=dense.solid.device)
        cells = dense.solid.view(torch.uint8) if dtype == torch.uint8 else dense.solid
        for start, shape in zip(dense.starts.tolist(), (dense.shapes + 2).tolist()):
            count = shape[0] * shape[1] * shape[2]
            torch.cumsum(cells[start:start + count].view(-1, shape[2]), dim=1, dtype=dtype,
                         out=prefix[start:start + count].view(-1, shape[2]))
        return cls(dense.solid, prefix, dense.starts, dense.shapes, dense.origins, dense.units)

    def voxel_index(self, volume_index: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Voxel ``[B, ..., 3]`` int64 (any range) holding world ``points [B, ..., 3]`` (m) of volumes ``volume_index [B]``."""
        lead = (-1,) + (1,) * (points.dim() - 2)
        origin = self.origins[volume_index].reshape(*lead, 3)
        unit = self.units[volume_index].reshape(*lead, 1)
        return torch.floor((points.detach().to(torch.float64) - origin) / unit).to(torch.int64)

    def voxel_centres(self, volume_index: torch.Tensor, ijk: torch.Tensor) -> torch.Tensor:
        """World centres ``[B, ..., 3]`` float64 (m) of voxels ``ijk [B, ..., 3]``."""
        lead = (-1,) + (1,) * (ijk.dim() - 2)
        origin = self.origins[volume_index].reshape(*lead, 3)
        unit = self.units[volume_index].reshape(*lead, 1)
        return origin + (ijk.to(torch.float64) + 0.5) * unit

    def solid_voxels(self, volume_index: torch.Tensor, ijk: torch.Tensor) -> torch.Tensor:
        """Solid flags ``[B, ...]`` of voxels ``ijk [B, ..., 3]`` (any range; outside = solid)."""
        lead = (-1,) + (1,) * (ijk.dim() - 2)
        padded = (self.shapes[volume_index] + 2).reshape(*lead, 3)  # padded shape
        p = torch.minimum((ijk + 1).clamp(min=0), padded - 1)  # out of range -> the solid border
        flat = (p[..., 0] * padded[..., 1] + p[..., 1]) * padded[..., 2] + p[..., 2]
        return self.solid[flat + self.starts[volume_index].reshape(lead)]

    def solid_at(self, volume_index: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Solid flags ``[B, ...]`` at world ``points [B, ..., 3]`` (m; outside a volume = solid)."""
        return self.solid_voxels(volume_index, self.voxel_index(volume_index, points))

    def column_counts(self, volume_index: torch.Tensor, ixy: torch.Tensor, k_low: torch.Tensor,
                      k_high: torch.Tensor) -> torch.Tensor:
        """Solid voxels ``[B, C]`` int64 with ``k_low <= k <= k_high`` in columns ``ixy [B, C, 2]``.

        ``k_low``, ``k_high`` ``[B]`` int64 (any range; empty when ``k_high < k_low``); voxels
        outside the volume count as solid. Two prefix lookups per column.
        """
        shape = self.shapes[volume_index] + 2  # [B, 3] padded
        p = torch.minimum((ixy + 1).clamp(min=0), shape[:, None, :2] - 1)  # [B, C, 2]
        base = (p[..., 0] * shape[:, 1, None] + p[..., 1]) * shape[:, 2, None] + self.starts[volume_index][:, None]
        low, high = k_low + 1, k_high + 2  # padded, high exclusive
        lo = torch.minimum(low.clamp(min=0), shape[:, 2])  # [B] within the padded column
        hi = torch.maximum(torch.minimum(high.clamp(min=0), shape[:, 2]), lo)
        # solid voxels at padded heights [lo, hi) = prefix[hi - 1] - prefix[lo - 1] (prefix[-1] = 0)
        top = self.column_prefix[base + (hi - 1).clamp(min=0)[:, None]].to(torch.int64)
        bottom = self.column_prefix[base + (lo - 1).clamp(min=0)[:, None]].to(torch.int64)
        inside = torch.where((hi > 0)[:, None], top, 0) - torch.where((lo > 0)[:, None], bottom, 0)
        beyond = (high - low).clamp(min=0) - (hi - lo)  # [B] band voxels above or below the volume
        return inside + beyond[:, None]


_CACHE_SIZE = 8  # the last four batches, fine and coarse
_PREPARED: dict[tuple[int, tuple[int, ...]], tuple[weakref.ref, SceneVolumes]] = {}


def coarsening_factors(units: torch.Tensor, unit: float) -> tuple[int, ...]:
    """Per volume of edge ``units [V]`` (m), the integer factor ``round(unit / u)`` (at least 1; all 1 for ``unit = 0``)."""
    if not unit or unit <= 0:
        return (1,) * int(units.numel())
    return tuple(max(1, math.floor(unit / u + 0.5)) for u in units.tolist())


def coarsen_volumes(volumes: SceneVolumes | DenseVolumes, factors: tuple[int, ...] | list[int]) -> DenseVolumes:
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
    volume and axis, ``f`` strided gathers and ANDs (no loop over voxels).
    """
    factors = [int(f) for f in factors]
    device = volumes.solid.device
    fine = volumes.shapes.tolist()
    coarse = [[-(-n // f) for n in shape] for shape, f in zip(fine, factors)]  # ceil
    sizes = [(a + 2) * (b + 2) * (c + 2) for a, b, c in coarse]
    starts = [0]
    for size in sizes[:-1]:
        starts.append(starts[-1] + size)
    solid = torch.ones(sum(sizes), dtype=torch.bool, device=device)
    for v, (f, start, (x, y, z), (cx, cy, cz)) in enumerate(zip(factors, volumes.starts.tolist(), fine, coarse)):
        source = volumes.solid[start:start + (x + 2) * (y + 2) * (z + 2)].view(x + 2, y + 2, z + 2)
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
    return DenseVolumes(solid, torch.tensor(starts, dtype=torch.int64, device=device)[:len(sizes)], shapes,
                        volumes.origins, units)


# --- the field ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FieldConstants:
    """The authors' constants (``config.yml`` and ``utils/occu.py`` of their code)."""

    stiffness: float = 2.0  # k
    offset: float = 0.15  # gamma (m): voxels horizontally closer than this are ignored
    exponent: float = 0.85  # a: weight 1 / (d - gamma + softening)^a - b
    threshold: float = 1.6  # b: the weight is 0 beyond gamma + b^(-1/a) = 0.725 m
    softening: float = 1e-4  # m, keeps the weight finite as d -> gamma
    scale: float = 6.0 / NUM_CELLS  # overall factor: ALPHA_COEFF 6 / 15,625 cells
    band_floor: float = 0.1  # m: the band starts at the higher foot, but at least here
    band_height: float = 0.9  # m: ... and ends this far above its start
    cap: float = 1.05  # |correction| <= cap * projection of dp on the correction's direction
    cell_size: float = CELL_SIZE  # m: the cells the constants count; a voxel weighs (unit / cell_size)^3

    @property
    def radius(self) -> float:
        """Horizontal distance (m) beyond which a voxel has no effect (0.725 m)."""
        return self.offset + self.threshold ** (-1.0 / self.exponent)


FIELD = FieldConstants()


@dataclass
class FieldOutput:
    """What the field did at one step (canonical frame of t, metres per 0.1 s step).

    displacement ``[B, 3]``: the network's horizontal root displacement (z = 0), before the
    field; correction ``[B, 3]``: the field's change to it (z = 0; zero where occupancy is
    masked). Both carry gradients to the network output. cells ``[B]`` (diagnostic, may be
    None): solid in-band scene voxels within the field's reach, in 8 cm-cell equivalents.
    """

    displacement: torch.Tensor
    correction: torch.Tensor
    cells: torch.Tensor | None = None


def voxel_weight(unit: float, constants: FieldConstants = FIELD) -> float:
    """How many of the constants' 8 cm cells one scene voxel of edge ``unit`` (m) counts: ``(unit / 0.08)^3``."""
    return (unit / constants.cell_size) ** 3


def column_weights(distance: torch.Tensor, constants: FieldConstants = FIELD) -> torch.Tensor:
    """``k * max(0, 1 / (d - gamma + eps)^a - b)`` for horizontal distances ``d > gamma`` (m), else 0."""
    beyond = distance > constants.offset
    gap = torch.where(beyond, distance - constants.offset, torch.ones_like(distance)) + constants.softening
    weight = constants.stiffness * torch.clamp(gap.pow(-constants.exponent) - constants.threshold, min=0.0)
    return torch.where(beyond, weight, torch.zeros_like(weight))


def column_window(unit: float, constants: FieldConstants = FIELD, device=None) -> torch.Tensor:
    """``[C, 2]`` int64 voxel-column offsets ``(di, dj)`` from the column under the anchor.

    Every column whose centre can lie in the field's annulus ``gamma < d <= radius`` for an
    anchor anywhere in the middle column (``|(di, dj)| unit`` within ``sqrt(2)/2`` units of
    it): C = 1,080 at 4 cm, 288 at 8 cm.
    """
    return _column_window(float(unit), constants.offset, constants.radius).to(device)


@functools.lru_cache(maxsize=16)
def _column_window(unit: float, offset: float, radius: float) -> torch.Tensor:
    n = math.ceil(radius / unit + 1.0)
    r = torch.arange(-n, n + 1)
    ij = torch.stack(torch.meshgrid(r, r, indexing="ij"), dim=-1).reshape(-1, 2)
    reach = torch.linalg.vector_norm(ij.to(torch.float64), dim=-1) * unit
    slack = math.sqrt(0.5) * unit + 1e-9
    return ij[(reach <= radius + slack) & (reach > offset - slack)]


def band_columns(scene: SceneVolumes, volume_index: torch.Tensor, frame: torch.Tensor, anchor: torch.Tensor,
                 lower: torch.Tensor, upper: torch.Tensor, window: torch.Tensor,
                 constants: FieldConstants = FIELD) -> tuple[torch.Tensor, torch.Tensor]:
    """The scene's voxel columns around each anchor: ``offsets [B, C, 2]`` and ``counts [B, C]``.

    anchor ``[B, 2]``: canonical position (m) in the frame ``[B, 4]`` of the step; window
    ``[C, 2]`` (:func:`column_window`) of columns around the one under the anchor; lower,
    upper ``[B]``: the band (m above the floor). offsets: each column centre minus the anchor,
    **in the canonical frame** (m); counts: its solid voxels whose centre height lies in
    ``[lower, upper]`` (outside the volume counts as solid), in 8 cm-cell equivalents
    (:func:`voxel_weight`). All rows must stand in volumes of one unit (that of ``window``).
    No gradient (the field's geometry is data, only the displacement is learned).
    """
    with torch.no_grad():
        f = frame.detach().to(torch.float64)
        rot = world_from_canonical(f[:, 2])[:, :2, :2]  # [B, 2, 2] canonical -> world
        anchor_world = torch.einsum("bij,bj->bi", rot, anchor.detach().to(torch.float64)) + f[:, :2]  # [B, 2]
        origin, unit = scene.origins[volume_index], scene.units[volume_index]  # [B, 3], [B]
        position = (anchor_world - origin[:, :2]) / unit[:, None]  # [B, 2] in voxels
        middle = torch.floor(position)
        # column centre - anchor, in voxels of the world grid, then metres in the canonical frame
        frac = (middle + 0.5 - position).to(anchor.dtype)  # [B, 2] in (-0.5, 0.5]
        local = torch.einsum("bji,bj->bi", rot, frac.to(torch.float64)).to(anchor.dtype)  # frac, canonical axes
        axes = rot.transpose(1, 2).to(anchor.dtype) * unit[:, None, None].to(anchor.dtype)  # [B, 2, 2]
        offsets = window.to(anchor.dtype) @ axes.transpose(1, 2) + (local * unit[:, None].to(anchor.dtype))[:, None]
        # voxel k's centre is at origin_z + (k + 0.5) unit; the band is closed, with a 1 um
        # tolerance so that centres on its edges (0.1 m is one at a 4 cm unit) are in
        low = lower.detach().to(torch.float64) - BAND_TOLERANCE
        high = upper.detach().to(torch.float64) + BAND_TOLERANCE
        k_low = torch.ceil((low - origin[:, 2]) / unit - 0.5).to(torch.int64)
        k_high = torch.floor((high - origin[:, 2]) / unit - 0.5).to(torch.int64)
        counts = scene.column_counts(volume_index, middle.to(torch.int64)[:, None, :] + window[None], k_low, k_high)
        counts = counts.to(anchor.dtype) * ((unit / constants.cell_size) ** 3).to(anchor.dtype)[:, None]
        return offsets, counts  # [B, C, 2], [B, C]


def field_correction(displacement: torch.Tensor, offsets: torch.Tensor, counts: torch.Tensor,
                     direction: str = "projection", constants: FieldConstants = FIELD) -> torch.Tensor:
    """The field's correction ``[B, J, 3]`` (m/step, z = 0) of ``displacement [B, J, 3]``.

    offsets: horizontal position of each column relative to the regulated joint (m,
    canonical), ``[C, 2]`` (one layout for all rows) or anything broadcasting to
    ``[B, J, C, 2]`` (``[B, 1, C, 2]`` in :func:`regulate`); counts: solid in-band cells per
    column (8 cm-cell equivalents, :func:`band_columns`), ``[B, C]`` or ``[B, J, C]``.
    ``direction``: ``"projection"`` (authors' code) or ``"velocity"`` (paper literally).
    Differentiable in ``displacement``; zero in free space and when moving away.
    """
    if direction not in ("projection", "velocity"):
        raise ValueError(f"field direction must be 'projection' or 'velocity', got {direction!r}")
    dp = displacement[..., :2]  # [B, J, 2] horizontal only
    offsets = offsets[..., :2].to(dp.dtype)
    if counts.dim() == 2:
        counts = counts[:, None, :]  # [B, 1, C]
    distance = torch.linalg.vector_norm(offsets, dim=-1)  # [C] or [B, J, C]
    unit = offsets / distance.clamp_min(1e-9)[..., None]  # [.., C, 2] toward the column
    weight = counts * column_weights(distance, constants)  # [B, J, C]
    if offsets.dim() == 2:  # one lattice: matrix products
        toward = torch.clamp(dp @ unit.T, min=0.0)  # [B, J, C] |dp| cos, if > 0
        push = (weight * toward) @ unit if direction == "projection" else None  # [B, J, 2]
    else:
        toward = torch.clamp((dp[..., None, :] * unit).sum(-1), min=0.0)  # [B, J, C]
        push = ((weight * toward)[..., None] * unit).sum(-2) if direction == "projection" else None
    if direction == "projection":
        raw = -constants.scale * push  # [B, J, 2]
    else:
        speed = torch.linalg.vector_norm(dp, dim=-1, keepdim=True).clamp_min(1e-12)  # [B, J, 1]
        raw = -constants.scale * (weight * toward).sum(-1, keepdim=True) / speed * dp  # [B, J, 2]
    # cap: |dv| <= cap * (dp . u) with u = -raw / |raw|, and never reverse: (dp + dv) . dp >= 0
    along = (dp * -raw).sum(-1, keepdim=True)  # [B, J, 1] = |raw| (dp . u) >= 0
    size2 = (raw * raw).sum(-1, keepdim=True)  # [B, J, 1] = |raw|^2
    speed2 = (dp * dp).sum(-1, keepdim=True)
    factor = torch.minimum(constants.cap * along / size2.clamp_min(1e-20), speed2 / along.clamp_min(1e-20))
    correction = raw * torch.clamp(factor, 0.0, 1.0)  # [B, J, 2]
    return torch.cat([correction, torch.zeros_like(correction[..., :1])], dim=-1)  # [B, J, 3]


def shift_basis(dtype=torch.float32, device=None) -> torch.Tensor:
    """``[284, 2]``: how a horizontal root-displacement change (m/step) moves a target vector.

    The predicted next pose moves rigidly: root position and the 21 joint positions by the
    change itself, the 22 joint velocities (m/s) by the change / 0.1 s. Future positions (in
    the frame of t + 1, which moves along) stay.
    """
    return _shift_basis().to(dtype=dtype, device=device)


@functools.cache
def _shift_basis() -> torch.Tensor:
    basis = torch.zeros(TARGET_LAYOUT.width, 2, dtype=torch.float64)
    start = TARGET_LAYOUT["next_state"].start
    for name, count, gain in (("root_position", 1, 1.0), ("joint_positions", 21, 1.0),
                              ("joint_velocities", 22, 1.0 / STEP_SECONDS)):
        first = start + STATE_LAYOUT[name].start
        rows = first + 3 * torch.arange(count)
        basis[rows, 0] = gain
        basis[rows + 1, 1] = gain
    return basis


def field_anchor(x: torch.Tensor, constants: FieldConstants = FIELD) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Anchor ``[B, 2]`` (feet's horizontal centre, canonical m) and band ``lower, upper [B]`` (m) of states ``x [B, 269]``."""
    feet = x[:, STATE_LAYOUT["joint_positions"]].reshape(-1, 21, 3)[:, _FEET]  # [B, 2, 3]
    lower = torch.clamp(feet[..., 2].amax(dim=1), min=constants.band_floor)  # [B]
    return feet[..., :2].mean(dim=1), lower, lower + constants.band_height


def regulate(y: torch.Tensor, x: torch.Tensor, frame: torch.Tensor,
             volumes: PackedVolumes | DenseVolumes | SceneVolumes, volume_index: torch.Tensor,
             occupancy_mask: torch.Tensor | None = None, direction: str = "projection",
             constants: FieldConstants = FIELD, field_unit: float = FIELD_UNIT) -> tuple[torch.Tensor, FieldOutput]:
    """Apply field regulation to a prediction, in physical units.

    y ``[B, 284]`` the prediction (TARGET_LAYOUT, denormalised); x ``[B, 269]`` the current state
    (STATE_LAYOUT, denormalised), which gives the feet (anchor and band); frame ``[B, 4]`` the
    canonical frame of step t in the world (origin x, y, heading, root z); volumes: the scene
    volumes (the batch's ``volumes``, any of the three forms), volume_index ``[B]`` which one
    each row stands in; occupancy_mask ``[B]`` bool, True where occupancy is given, False where
    masked (no field); field_unit (m): the scene resolution the field sees, each volume
    coarsened by ``round(field_unit / unit)`` (a coarse voxel free if any of its voxels is,
    :func:`coarsen_volumes`; prepared once per batch, :meth:`SceneVolumes.of`); 0 = the
    volumes as they are. Returns the regulated ``y [B, 284]`` and the :class:`FieldOutput`.
    """
    scene = SceneVolumes.of(volumes, field_unit)
    volume_index = volume_index.to(scene.starts.device)
    anchor, lower, upper = field_anchor(x, constants)
    root_next = y[:, TARGET_LAYOUT["next_state"]][:, STATE_LAYOUT["root_position"]]  # [B, 3] in frame t
    displacement = torch.cat([root_next[:, :2], torch.zeros_like(root_next[:, 2:])], dim=-1)  # [B, 3]
    units = scene.units[volume_index]  # [B]
    active = torch.ones_like(units, dtype=torch.bool) if occupancy_mask is None else occupancy_mask.to(units.device)
    correction = torch.zeros_like(displacement)
    cells = torch.zeros_like(displacement[:, 0])
    for unit in torch.unique(units[active]).tolist():
        rows = (active & (units == unit)).nonzero().flatten()
        everything = rows.numel() == y.shape[0]
        parts = [t if everything else t[rows] for t in (volume_index, frame, anchor, lower, upper, displacement)]
        window = column_window(unit, constants, scene.starts.device)  # [C, 2]
        offsets, counts = band_columns(scene, *parts[:5], window, constants)  # [R, C, 2], [R, C]
        part = field_correction(parts[5][:, None], offsets[:, None], counts, direction, constants)[:, 0]
        distance = torch.linalg.vector_norm(offsets, dim=-1)
        total = torch.where((distance > constants.offset) & (distance <= constants.radius), counts, 0.0).sum(-1)
        if everything:
            correction, cells = part, total
        else:
            correction = correction.index_put((rows,), part)
            cells = cells.index_put((rows,), total)
    shifted = y + correction[:, :2] @ shift_basis(y.dtype, y.device).T  # [B, 284]
    return shifted, FieldOutput(displacement, correction, cells)
