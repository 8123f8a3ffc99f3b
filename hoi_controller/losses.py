"""Training objective of the controller (paper section 3.5)::

    L = w_rot * L1(rotations) + w_other * L2(rest) + alpha * L_pen + beta * L_field

* Reconstruction, on normalised vectors (TARGET_LAYOUT): mean absolute error over the 6D
  rotation slices of the next state (root and 21 joint rotations, 132 values) and mean
  squared error over the other 152 values.
* Penetration ``L_pen = sum_j O(p_j) |ref(p_j) - p_j|`` over the 22 predicted joints ``p_j``
  of the next state (canonical frame of t, taken to the world with the step's ``frame``),
  looked up in the **scene volume** of the sample (the batch's ``volumes``, 4 cm voxels in
  MOB; True = solid, outside the volume = solid): ``O(p_j)`` = the joint's voxel is solid,
  ``ref(p_j)`` = the centre of the nearest free voxel (Euclidean distance from ``p_j``),
  searched in a window of ``+-window`` voxels (5: +-0.2 m at 4 cm) around the joint's voxel
  (:func:`nearest_free_voxels`). The search is exact for joints within ``window + 0.5``
  voxels (0.22 m) of free space: cubes of 3^3, 7^3 and 11^3 voxels in turn, each only for
  the joints the previous one could not settle. A joint with no free voxel in its window (deeper than 0.22 m) is pulled toward the
  current root (step t's pelvis, in free space on real data) with the window's lower bound
  ``(window + 0.5) * unit`` as its depth, so deep penetration still has a gradient and a
  bounded loss. ``ref`` is a constant, so the gradient pulls each penetrating joint straight
  toward free space. Summed over joints, averaged over the samples whose occupancy is
  visible to the model (``occupancy_mask``). About 0 on ground-truth motion (tested on real
  windows), unlike a lookup in the conservative 25^3 canonical grid.
* Field ``L_field = (|dp_field| / |dp|)^2 + |dp|^2`` on the root's horizontal displacement
  ``dp`` (m per 0.1 s step) before the field, and the field's correction ``dp_field``; the
  ratio is 0 where ``|dp| < 1 mm`` (authors' code). Averaged over the batch.

:func:`controller_loss` returns every term separately; a term switched off in the config
(ablations "w/o L_pen", "w/o L_field") is still reported, detached, but not added.

Cost: one voxel lookup per joint, plus 27, 343 and 1,331 lookups per penetrating joint not
settled by the smaller cubes, so deep penetration costs more. The batch's padded dense volumes
are made once and kept on them (:class:`~mob_builder.canonical.volumes.SceneVolumes`, shared
with the field and canonical occupancy).
"""

from __future__ import annotations

import functools

import torch

from hoi_controller.config import LossConfig
from hoi_controller.field import FieldOutput
from mob_builder.canonical.features import STATE_LAYOUT, TARGET_LAYOUT, frame_root, frame_to_world, state_joints
from mob_builder.canonical.volumes import SceneVolumes, grid_coordinates, padded_index, padded_strides

MIN_SPEED = 1e-3  # m/step: below this the field ratio is taken as 0 (authors' code)


def rotation_mask(device=None) -> torch.Tensor:
    """``[284]`` bool: True on the 6D rotation values of the next state (L1), False elsewhere (L2)."""
    mask = torch.zeros(TARGET_LAYOUT.width, dtype=torch.bool, device=device)
    start = TARGET_LAYOUT["next_state"].start
    for name in ("root_rotation", "joint_rotations"):
        s = STATE_LAYOUT[name]
        mask[start + s.start: start + s.stop] = True
    return mask


def reconstruction_terms(y_pred: torch.Tensor, y_true: torch.Tensor) -> dict[str, torch.Tensor]:
    """``{"rotation": mean |d| over rotation values, "other": mean d^2 over the rest}``, d = pred - true.

    y_pred, y_true ``[B, 284]`` (normalised TARGET_LAYOUT vectors).
    """
    rot = rotation_mask(y_pred.device)
    diff = y_pred - y_true
    return {"rotation": diff[:, rot].abs().mean(), "other": diff[:, ~rot].pow(2).mean()}


def predicted_joints(y: torch.Tensor) -> torch.Tensor:
    """``[B, 22, 3]`` root + 21 joints of the next state (m, canonical frame of t) from ``y [B, 284]`` (physical)."""
    return state_joints(y[:, TARGET_LAYOUT["next_state"]])


PENETRATION_WINDOW = 5  # voxels: nearest-free search radius (0.2 m at 4 cm: an 11^3 window)
_BLOCK = 2_000_000  # candidate voxels per block of the search (bounds the temporaries to ~50 MB)


@functools.lru_cache(maxsize=8)
def _cube(radius: int) -> torch.Tensor:
    """``[(2r+1)^3, 3]`` int64 voxel offsets of a cube of half-width ``radius``."""
    r = torch.arange(-radius, radius + 1)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)


def _stages(window: int) -> list[int]:
    """Cube half-widths tried in turn: 1, 3, then the window (each settles what it can)."""
    return sorted({r for r in (1, 3) if r < window} | {window})


def nearest_free_voxels(scene: SceneVolumes, volume_index: torch.Tensor, points: torch.Tensor,
                        window: int = PENETRATION_WINDOW) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre of the free voxel nearest to each world point, within ``+-window`` voxels.

    volume_index ``[R]``, points ``[R, 3]`` (m). Returns ``ref [R, 3]`` float64 world centres
    and ``found [R]`` bool (False: no free voxel in the window; ``ref`` is then meaningless).
    Exact (the nearest free centre of the whole volume, outside counting as solid) when that
    lies within ``window + 0.5`` voxels. Cubes of half-width 1, 3 and ``window`` are tried in
    turn, each only for the points the previous one could not settle (a free voxel found
    within ``r + 0.5`` voxels is the nearest: anything outside a cube of half-width ``r`` is
    farther). Points whose cube lies inside the padded volume use flat offsets, the others
    (near or beyond its faces) clamp every candidate; points more than ``window`` voxels
    outside their volume are not searched (nothing free in reach).
    """
    count = points.shape[0]
    p = points.detach().to(torch.float64)
    unit = scene.units[volume_index]  # [R]
    ijk = scene.voxel_index(volume_index, p)  # [R, 3]
    # (candidate centre - point) / unit = offset + frac
    position = grid_coordinates(p, scene.origins[volume_index], unit[:, None])  # [R, 3] in voxels
    frac = ((ijk.to(torch.float64) + 0.5) - position).to(torch.float32)
    best = torch.full((count,), float("inf"), device=p.device)  # squared distance (voxels^2)
    choice = torch.zeros((count, 3), dtype=torch.int64, device=p.device)  # offset of the nearest free voxel
    shape = scene.shapes[volume_index]  # [R, 3]
    stride = padded_strides(shape)  # [R, 3]
    centre_flat = padded_index(ijk, shape, scene.starts[volume_index])  # [R]
    # a point more than ``window`` voxels outside its volume has nothing free in reach
    far = ((ijk < -window) | (ijk >= shape + window)).any(-1)
    todo = (~far).nonzero().flatten()
    for radius in _stages(window):
        cube = _cube(radius).to(p.device)  # [M, 3]
        cube_f = cube.to(torch.float32)
        square = (cube_f * cube_f).sum(-1)  # [M]
        # the cube stays within the padded volume: one flat offset per candidate
        interior = ((ijk[todo] >= radius - 1) & (ijk[todo] <= shape[todo] - radius)).all(-1)
        step = max(1, _BLOCK // cube.shape[0])
        for fast, rows_all in ((True, todo[interior]), (False, todo[~interior])):
            for start in range(0, rows_all.numel(), step):
                rows = rows_all[start:start + step]
                if fast:
                    st = stride[rows]  # integer matmul is CPU-only: spelled out
                    flat = centre_flat[rows, None] + st[:, :1] * cube[:, 0] + st[:, 1:2] * cube[:, 1] + cube[:, 2]
                    solid = scene.solid[flat]  # [n, M]
                else:
                    solid = scene.solid_voxels(volume_index[rows], ijk[rows, None, :] + cube)  # [n, M]
                # |offset + frac|^2 = |offset|^2 + 2 offset . frac + |frac|^2 (the last is added below)
                d2 = torch.addmm(square[None], frac[rows], cube_f.T, alpha=2.0).masked_fill_(solid, float("inf"))
                value, arg = d2.min(dim=1)  # [n]
                best[rows], choice[rows] = value, cube[arg]
        best[todo] = best[todo] + (frac[todo] * frac[todo]).sum(-1)
        todo = todo[~(best[todo] <= (radius + 0.5) ** 2)]  # not settled: the nearest may lie outside
        if todo.numel() == 0:
            break
    ref = scene.voxel_centres(volume_index, ijk + choice)  # [R, 3]
    return ref, torch.isfinite(best)


def penetration_per_sample(joints: torch.Tensor, frame: torch.Tensor,
                           volumes: SceneVolumes, volume_index: torch.Tensor,
                           active: torch.Tensor | None = None, window: int = PENETRATION_WINDOW) -> torch.Tensor:
    """``[B]``: ``sum_j O(p_j) |ref(p_j) - p_j|`` (m) in the scene volumes.

    joints ``[B, J, 3]`` canonical positions (m) in the frame of step t, ``frame [B, 4]`` (origin
    x, y, heading, root z); volumes and volume_index ``[B]`` as in the batch; active ``[B]``
    bool: only these samples are evaluated (others 0). Differentiable in ``joints``.
    """
    scene = SceneVolumes.of(volumes)
    volume_index = volume_index.to(scene.device)
    world = frame_to_world(joints, frame)  # [B, J, 3]
    solid = scene.solid_at(volume_index, world)  # [B, J]
    if active is not None:
        solid = solid & active[:, None]
    loss = joints.new_zeros(joints.shape[0])
    rows, cols = solid.nonzero(as_tuple=True)
    if rows.numel() == 0:
        return loss
    vol = volume_index[rows]
    p = world[rows, cols]  # [R, 3], carries the gradient
    ref, found = nearest_free_voxels(scene, vol, p, window)
    # no free voxel within the window: pull toward step t's root with the window's lower bound as depth
    root = frame_root(frame)[rows].to(torch.float64)  # [R, 3]
    toward = root - p.detach().to(torch.float64)
    distance = torch.linalg.vector_norm(toward, dim=-1, keepdim=True)
    bound = (window + 0.5) * scene.units[vol][:, None]
    fallback = p.detach().to(torch.float64) + bound * toward / distance.clamp_min(1e-9)
    ref = torch.where(found[:, None], ref, fallback).to(p.dtype)
    keep = found | (distance[:, 0] > 1e-6)
    gap = ref - p
    depth = torch.sqrt((gap * gap).sum(-1).clamp_min(1e-12))  # [R] m
    return loss.index_add(0, rows, torch.where(keep, depth, torch.zeros_like(depth)))


def field_loss_terms(field: FieldOutput) -> dict[str, torch.Tensor]:
    """``{"field_ratio": mean (|dp_field| / |dp|)^2, "field_speed": mean |dp|^2}`` (dp in m/step)."""
    speed = torch.linalg.vector_norm(field.displacement, dim=-1)  # [B]
    size = torch.sqrt((field.correction * field.correction).sum(-1).clamp_min(1e-20))  # [B], safe at 0
    ratio = torch.where(speed < MIN_SPEED, torch.zeros_like(speed), size / speed.clamp_min(MIN_SPEED))
    return {"field_ratio": ratio.pow(2).mean(), "field_speed": speed.pow(2).mean()}


def controller_loss(y_pred: torch.Tensor, y_true: torch.Tensor, frame: torch.Tensor | None,
                    volumes: SceneVolumes | None, volume_index: torch.Tensor | None,
                    occupancy_mask: torch.Tensor | None, normalizer, config: LossConfig,
                    field: FieldOutput | None = None) -> dict[str, torch.Tensor]:
    """Every term of the objective and their weighted sum, as scalar tensors.

    y_pred ``[B, 284]`` normalised prediction (after field regulation, e.g.
    ``Prediction.y``); y_true ``[B, 284]`` normalised target; frame ``[B, 4]`` the canonical
    frame of the step in the world (physical: origin x, y, heading, root z; the batch's
    ``frame[:, t]``); volumes, volume_index ``[B]``: the batch's scene volumes (volumes None:
    no penetration term); occupancy_mask ``[B]`` bool, True = given, False = masked (those
    samples get no penetration term); normalizer: ``model.Normalizer``; field: ``Prediction.field``.
    Keys: ``rotation``, ``other``, ``penetration``, ``field``, ``field_ratio``,
    ``field_speed``, ``total``.
    """
    terms = reconstruction_terms(y_pred, y_true)
    zero = y_pred.new_zeros(())
    penetration = zero
    if volumes is not None:
        joints = predicted_joints(normalizer.denormalise("y", y_pred))  # [B, 22, 3] m
        per_sample = penetration_per_sample(joints, frame, volumes, volume_index, occupancy_mask)
        if occupancy_mask is not None:
            penetration = per_sample.sum() / occupancy_mask.sum().clamp_min(1).to(per_sample.dtype)
        else:
            penetration = per_sample.mean()
    if field is not None:
        terms.update(field_loss_terms(field))
    else:
        terms.update(field_ratio=zero, field_speed=zero)
    terms["field"] = config.field_ratio_weight * terms["field_ratio"] + config.field_speed_weight * terms["field_speed"]
    terms["penetration"] = penetration
    total = config.rotation_weight * terms["rotation"] + config.other_weight * terms["other"]
    if config.use_penetration:
        total = total + config.penetration_weight * terms["penetration"]
    if config.use_field:
        total = total + config.field_weight * terms["field"]
    switched_off = ([] if config.use_penetration else ["penetration"]) + \
        ([] if config.use_field else ["field", "field_ratio", "field_speed"])
    for name in switched_off:  # reported for monitoring, never trained on
        terms[name] = terms[name].detach()
    terms["total"] = total
    return terms
