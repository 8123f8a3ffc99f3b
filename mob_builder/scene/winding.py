"""Inside of scene meshes: the generalized winding number, in absolute value per part.

A voxel is inside when its centre's generalized winding number with respect to some part
(connected component, :func:`mob_builder.scene.mesh.clean_mesh`) is at least 1/2 in absolute
value: robust to holes, double-sided faces (their twins are dropped when cleaning),
self-intersections and parts released inside-out. Two evaluations, one per kind of part:

* **closed parts** (every edge used by exactly two faces): the winding number is the integer
  count of signed ray crossings, computed for all closed parts at once on the voxel lattice
  (below); the cost grows with the number of crossings, i.e. with surface area over unit squared;
* **open parts** (holes, single sheets): libigl's exact winding number
  (``igl.winding_number``, a sum of solid angles) at the voxel centres of the part's bounding
  box not already known solid; an open part whose cost (centres x faces) exceeds
  :data:`EXACT_BUDGET` falls back to the lattice estimate below. A flat open part is skipped:
  off its plane it subtends less than a hemisphere, so ``|w| < 1/2`` (its plane's voxels are
  surface voxels anyway).

The generalized winding number of a point is the average, over all ray directions, of the
signed count of surface crossings along the ray (+1 entering a part, -1 leaving); it is exactly
the number of enclosing parts for closed parts and degrades gracefully (a fraction) near holes,
double-sided faces and self-intersections. We estimate it at every voxel centre from the six
axis rays (+-x, +-y, +-z), which the voxel lattice makes cheap: the crossings of every column of
centres with every triangle come from :func:`mob_builder.voxelize.column_crossings` (the body
voxelizer's containment rule), along z and, with the axes cycled, along x and y; the cost grows
with the number of crossings, i.e. with surface area over unit squared.

In a column with crossing steps ``s_n`` (sorted by height) and total ``T = sum s_n``, the ray
from below counts ``c(k) = sum of s_n below centre k`` and the ray from above ``c(k) - T``; a
closed column has ``T = 0`` and both agree. The estimate is the mean of the six counts,
``w = sum over axes (2 c - T) / 6``, and a centre is inside when ``|w| >= 1/2``. Parts are turned
outward first (:func:`mob_builder.scene.mesh.clean_mesh`), so that an inside-out part counts +1
like the others (the winding number "in absolute value per part"): an open-bottomed sofa scores
5/6 inside (five rays enter it), a single open sheet 1/6 on each side (not solid).
"""

from __future__ import annotations

import numpy as np
import torch

from mob_builder.voxelize import column_crossings

#: Largest open part (voxel centres x faces) given libigl's exact winding number.
EXACT_BUDGET = 200_000_000
#: Voxels beyond an open part's bounding box where its winding number is evaluated.
OPEN_MARGIN = 2

#: Axis orders that put each axis last while keeping the frame right-handed (cyclic).
_CYCLES = ((0, 1, 2), (1, 2, 0), (2, 0, 1))


def winding_estimate(coords: np.ndarray, faces: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """``6 w`` at every voxel centre, ``[X, Y, Z]`` int16 (``w`` the six-ray winding number).

    coords ``[V, 3]`` vertex grid coordinates (voxel ``i`` spans ``[i, i + 1)``), faces ``[F, 3]``.
    """
    total = np.zeros(shape, dtype=np.int16)
    faces_t = torch.as_tensor(np.asarray(faces, dtype=np.int64))
    for cycle in _CYCLES:
        cyc_shape = tuple(int(shape[a]) for a in cycle)
        nz = cyc_shape[2]
        cyc = torch.as_tensor(np.ascontiguousarray(coords[:, cycle].T, dtype=np.float32))[:, None, :]
        crossings = column_crossings(cyc, faces_t, cyc_shape)
        if crossings is None:
            continue
        _, column, step, layer = crossings
        column, step, layer = column.numpy(), step.numpy().astype(np.int16), layer.numpy()
        columns = cyc_shape[0] * cyc_shape[1]
        diff = np.zeros(columns * (nz + 1), dtype=np.int16)
        np.add.at(diff, column * (nz + 1), -step)  # start every column at -T (sum of its steps)
        np.add.at(diff, column * (nz + 1) + layer, 2 * step)
        counts = np.cumsum(diff.reshape(columns, nz + 1)[:, :nz], axis=1, dtype=np.int16).reshape(cyc_shape)
        total += np.transpose(counts, np.argsort(cycle))
    return total


def open_parts(faces: np.ndarray, part: np.ndarray) -> np.ndarray:
    """``[P]`` bool: parts with an edge not used by exactly two of their faces."""
    count = int(part.max()) + 1 if len(part) else 0
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, inverse, uses = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    bad = uses[inverse.reshape(-1)] != 2
    out = np.zeros(count, dtype=bool)
    out[np.tile(part, 3)[bad]] = True
    return out


def inside_voxels(coords: np.ndarray, faces: np.ndarray, part: np.ndarray, shape: tuple[int, int, int],
                  skip: np.ndarray | None = None, exact_budget: int = EXACT_BUDGET) -> np.ndarray:
    """Voxels ``[X, Y, Z]`` bool whose centre has ``|winding number| >= 1/2`` for some part.

    coords ``[V, 3]`` vertex grid coordinates, faces ``[F, 3]``, part ``[F]`` (outward parts);
    ``skip``: ``[X, Y, Z]`` bool voxels already known solid (surface voxels), not evaluated.
    """
    import igl

    is_open = open_parts(faces, part)
    order = np.argsort(part, kind="stable")
    bounds = np.searchsorted(part[order], np.arange(len(is_open) + 1))
    vertices = np.ascontiguousarray(coords, dtype=np.float64)
    closed = [order[bounds[p]:bounds[p + 1]] for p in np.nonzero(~is_open)[0]]
    inside = np.zeros(shape, dtype=bool)
    if closed:
        inside |= np.abs(winding_estimate(vertices, faces[np.concatenate(closed)], shape)) >= 3
    known = inside if skip is None else inside | skip
    flat = planar_parts(vertices, faces, part, len(is_open))
    over_budget = []
    shape_arr = np.asarray(shape)
    for p in np.nonzero(is_open & ~flat)[0]:  # a flat part's |w| < 1/2 off its plane: nothing to fill
        part_faces = faces[order[bounds[p]:bounds[p + 1]]]
        corners = vertices[part_faces].reshape(-1, 3)
        # centres i + 0.5 in the part's box and OPEN_MARGIN voxels beyond: an open part's |w|
        # can pass 1/2 just outside its box (beside a sheet, above an open-bottomed shell)
        lo = np.maximum(np.ceil(corners.min(0) - 0.5 - OPEN_MARGIN), 0).astype(np.int64)
        hi = np.minimum(np.floor(corners.max(0) - 0.5 + OPEN_MARGIN), shape_arr - 1).astype(np.int64)
        if (hi < lo).any():
            continue
        box = tuple(slice(a, b + 1) for a, b in zip(lo, hi))
        index = np.argwhere(~known[box])
        if len(index) * len(part_faces) > exact_budget:
            over_budget.append(order[bounds[p]:bounds[p + 1]])
            continue
        if not len(index):
            continue
        used, local = np.unique(part_faces, return_inverse=True)  # libigl's cost grows with the vertices passed
        winding = igl.winding_number(vertices[used], local.reshape(-1, 3).astype(np.int64), index + lo + 0.5)
        hit = index[np.abs(winding) >= 0.5]
        inside[box][tuple(hit.T)] = True
    if over_budget:
        inside |= np.abs(winding_estimate(vertices, faces[np.concatenate(over_budget)], shape)) >= 3
    return inside


def planar_parts(vertices: np.ndarray, faces: np.ndarray, part: np.ndarray, count: int,
                 tolerance: float = 1e-6) -> np.ndarray:
    """``[P]`` bool: parts whose vertices lie on one plane (within ``tolerance`` voxels)."""
    corners = vertices[faces].reshape(-1, 3)
    owner = np.repeat(part, 3)
    n = np.maximum(np.bincount(owner, minlength=count), 1)
    mean = np.stack([np.bincount(owner, weights=corners[:, k], minlength=count) for k in range(3)], 1) / n[:, None]
    centred = corners - mean[owner]
    cov = np.zeros((count, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(owner, weights=centred[:, a] * centred[:, b], minlength=count)
    smallest = np.linalg.eigvalsh(cov / n[:, None, None])[:, 0]
    return smallest <= tolerance ** 2
