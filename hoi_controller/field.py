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
(:class:`~mob_builder.canonical.volumes.SceneVolumes`, the fine scene volume of each
sequence, 4 cm in MOB, True = solid; outside the volume counts as solid) coarsened to
``field_unit`` (``ModelConfig.field_unit``, default 0.08 m; 0 = as they are) by the integer
factor ``round(field_unit / unit)`` per volume, a coarse voxel **solid only where all its
voxels are** (free if any is; :func:`~mob_builder.canonical.volumes.coarsen_volumes`, same
origin, blocks anchored at voxel 0; :meth:`~mob_builder.canonical.volumes.SceneVolumes.of`
makes it once per batch and keeps it on the batch's volumes). The authors' code ran the field
on an 8 cm global grid; the fine 4 cm scene is tighter than what it saw (see "On ground
truth"). The penetration loss (``hoi_controller.losses``) keeps reading the fine volumes. The
25^3 canonical grid (8 cm cells, a cell is occupied when it merely *intersects* solid scene)
is far too conservative: MOB scenes are tight (solid is everywhere the body never went), and
on ground-truth motion that grid put most limb joints in "occupied" cells and made the field
remove most of the root motion.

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
elementwise work. Per batch, on top: the padded dense volumes (shared with the penetration
loss and canonical occupancy), the coarsened ones and their prefix sums, each made once and
kept on the batch's volumes, so the steps of a rollout reuse them.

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
from dataclasses import dataclass

import torch

from mob_builder.canonical.features import (
    STATE_LAYOUT,
    STEP_SECONDS,
    TARGET_LAYOUT,
    state_joints,
    world_from_canonical,
)
from mob_builder.canonical.occupancy import CELL_SIZE, NUM_CELLS
from mob_builder.canonical.volumes import SceneVolumes, grid_coordinates
from mob_builder.conventions import BODY_JOINT_NAMES

FIELD_UNIT = CELL_SIZE  # m: the scene unit the field sees by default (the authors' 8 cm grid)
BAND_TOLERANCE = 1e-6  # m: voxel centres this close outside the band's edges count as in it
_FEET = [BODY_JOINT_NAMES.index("left_foot"), BODY_JOINT_NAMES.index("right_foot")]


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
        position = grid_coordinates(anchor_world, origin[:, :2], unit[:, None])  # [B, 2] in voxels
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
        k_low = torch.ceil(grid_coordinates(low, origin[:, 2], unit) - 0.5).to(torch.int64)
        k_high = torch.floor(grid_coordinates(high, origin[:, 2], unit) - 0.5).to(torch.int64)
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
    feet = state_joints(x)[:, _FEET]  # [B, 2, 3]
    lower = torch.clamp(feet[..., 2].amax(dim=1), min=constants.band_floor)  # [B]
    return feet[..., :2].mean(dim=1), lower, lower + constants.band_height


def regulate(y: torch.Tensor, x: torch.Tensor, frame: torch.Tensor,
             volumes: SceneVolumes, volume_index: torch.Tensor,
             occupancy_mask: torch.Tensor | None = None, direction: str = "projection",
             constants: FieldConstants = FIELD, field_unit: float = FIELD_UNIT) -> tuple[torch.Tensor, FieldOutput]:
    """Apply field regulation to a prediction, in physical units.

    y ``[B, 284]`` the prediction (TARGET_LAYOUT, denormalised); x ``[B, 269]`` the current state
    (STATE_LAYOUT, denormalised), which gives the feet (anchor and band); frame ``[B, 4]`` the
    canonical frame of step t in the world (origin x, y, heading, root z); volumes: the scene
    volumes (the batch's ``volumes``), volume_index ``[B]`` which one each row stands in;
    occupancy_mask ``[B]`` bool, True where occupancy is given, False where masked (no
    field); field_unit (m): the scene resolution the field sees, each volume coarsened by
    ``round(field_unit / unit)`` (a coarse voxel free if any of its voxels is; made once per
    batch, :meth:`SceneVolumes.of`); 0 = the volumes as they are. Returns the regulated ``y [B, 284]`` and the :class:`FieldOutput`.
    """
    scene = SceneVolumes.of(volumes, field_unit)
    volume_index = volume_index.to(scene.device)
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
        window = column_window(unit, constants, scene.device)  # [C, 2]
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
