"""Surface voxels of triangles: every voxel a triangle passes through, by an exact overlap test.

Work is done in grid coordinates (voxel ``i`` spans ``[i, i + 1)``, as
:func:`mob_builder.canonical.volumes.grid_coordinates`). Per triangle, candidates are the
voxels of the columns along its dominant normal axis that its projection's box covers,
restricted to the layers its plane crosses within each column (at most four, since that axis
carries at least 1/sqrt(3) of the normal), then kept by the separating-axis triangle-box test
(Akenine-Moeller: box axes, the plane normal, the nine edge cross products). Triangles are
first split along their longest edge until every edge is at most :data:`MAX_EDGE_VOXELS`
voxels, so that a sliver's projected box stays close to its area: the cost grows with the
number of surface voxels, not with a subdivision finer than the voxels.

A voxel is the half-open box ``[i, i + 1)``: a triangle lying exactly on the plane between two
voxels marks the upper one only, as a point on that plane belongs to it.
"""

from __future__ import annotations

import numpy as np

#: Longest triangle edge (voxels) kept before candidate enumeration.
MAX_EDGE_VOXELS = 4.0
#: Candidate voxels tested per array pass (bounds the temporaries: about 200 bytes each).
CHUNK = 1 << 20
#: The half-open box's upper faces are pulled in by this much (voxels).
_OPEN = 1e-7


def split_long_edges(triangles: np.ndarray, max_edge: float = MAX_EDGE_VOXELS) -> np.ndarray:
    """Triangles ``[T, 3, 3]`` split at the midpoint of their longest edge until no edge exceeds ``max_edge``."""
    done, todo = [], triangles
    while len(todo):
        lengths = np.linalg.norm(todo - np.roll(todo, -1, axis=1), axis=2)  # edge k: corner k -> k+1
        longest = lengths.argmax(1)
        long = lengths[np.arange(len(todo)), longest] > max_edge
        done.append(todo[~long])
        todo, longest = todo[long], longest[long]
        if not len(todo):
            break
        rows = np.arange(len(todo))
        a = todo[rows, longest]
        b = todo[rows, (longest + 1) % 3]
        c = todo[rows, (longest + 2) % 3]
        mid = 0.5 * (a + b)
        todo = np.concatenate([np.stack([a, mid, c], 1), np.stack([mid, b, c], 1)])
    return np.concatenate(done) if done else triangles[:0]


def _repeat(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(owner, local index) of ``counts.sum()`` items, ``counts[n]`` of them owned by ``n``."""
    owner = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(len(owner)) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, local


def _overlaps(tri: np.ndarray, voxel: np.ndarray) -> np.ndarray:
    """Separating-axis test of triangles ``[C, 3, 3]`` against half-open voxels ``[C, 3]`` (int)."""
    half = 0.5 - 0.5 * _OPEN
    v = tri - (voxel + half)[:, None, :]  # box centred at 0, half-size `half`
    x = [np.ascontiguousarray(v[:, k, 0]) for k in range(3)]
    y = [np.ascontiguousarray(v[:, k, 1]) for k in range(3)]
    z = [np.ascontiguousarray(v[:, k, 2]) for k in range(3)]
    ex = [x[(k + 1) % 3] - x[k] for k in range(3)]  # edge k: v_k -> v_{k+1}
    ey = [y[(k + 1) % 3] - y[k] for k in range(3)]
    ez = [z[(k + 1) % 3] - z[k] for k in range(3)]
    nx, ny, nz = ey[0] * ez[1] - ez[0] * ey[1], ez[0] * ex[1] - ex[0] * ez[1], ex[0] * ey[1] - ey[0] * ex[1]
    ok = np.abs(nx * x[0] + ny * y[0] + nz * z[0]) <= half * (np.abs(nx) + np.abs(ny) + np.abs(nz))
    # the nine axes unit_a x edge_k; each projects two of the three corners to the same value
    for k in range(3):
        i, j = k, (k + 2) % 3  # corner j is the one off edge k
        for pa, pb, qa, qb in ((y, z, ez[k], ey[k]), (z, x, ex[k], ez[k]), (x, y, ey[k], ex[k])):
            # unit_x x e = (0, -ez, ey): p = ey z - ez y, and cyclically for y and z
            p0 = qb * pb[i] - qa * pa[i]
            p1 = qb * pb[j] - qa * pa[j]
            r = half * (np.abs(qa) + np.abs(qb))
            ok &= (np.minimum(p0, p1) <= r) & (np.maximum(p0, p1) >= -r)
    return ok


def surface_voxels(triangles: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Voxels ``[X, Y, Z]`` bool that triangles ``[T, 3, 3]`` (grid coordinates) pass through."""
    shape_arr = np.asarray(shape, dtype=np.int64)
    out = np.zeros(int(np.prod(shape_arr)), dtype=bool)
    lo, hi = triangles.min(1), triangles.max(1)
    inside = ((hi >= 0) & (lo < shape_arr)).all(1)
    tris = split_long_edges(triangles[inside])
    if not len(tris):
        return out.reshape(shape)
    normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    keep = np.abs(normal).sum(1) > 0
    tris, normal = tris[keep], normal[keep]
    dominant = np.abs(normal).argmax(1)
    for d in range(3):
        sel = dominant == d
        if sel.any():
            _raster_axis(tris[sel], normal[sel], d, shape_arr, out)
    return out.reshape(shape)


def _raster_axis(tris: np.ndarray, normal: np.ndarray, d: int, shape: np.ndarray, out: np.ndarray) -> None:
    a, b = [k for k in range(3) if k != d]
    lo = np.floor(tris.min(1)).astype(np.int64)
    hi = np.floor(tris.max(1)).astype(np.int64)
    lo_c, hi_c = np.maximum(lo, 0), np.minimum(hi, shape - 1)
    span_a = np.maximum(hi_c[:, a] - lo_c[:, a] + 1, 0)
    span_b = np.maximum(hi_c[:, b] - lo_c[:, b] + 1, 0)
    columns = span_a * span_b
    # chunks of triangles whose columns (times up to 4 layers) fit in about CHUNK candidates
    total = np.cumsum(columns * 4)
    start = 0
    while start < len(tris):
        done = int(total[start - 1]) if start else 0
        stop = max(int(np.searchsorted(total, done + CHUNK, side="right")), start + 1)
        part = slice(start, stop)
        _raster_chunk(tris[part], normal[part], d, a, b, lo_c[part], hi_c[part], span_a[part], columns[part],
                      shape, out)
        start = stop


def _raster_chunk(tris, normal, d, a, b, lo_c, hi_c, span_a, columns, shape, out) -> None:
    owner, local = _repeat(columns)
    if not len(owner):
        return
    ia = lo_c[owner, a] + local % span_a[owner]
    ib = lo_c[owner, b] + local // span_a[owner]
    # 2-D prefilter: keep the columns whose square the triangle's projection overlaps (the
    # three edge normals of the projection; the box axes hold by construction)
    keep = np.ones(len(owner), dtype=bool)
    pa, pb = tris[:, :, a], tris[:, :, b]
    centre_a, centre_b = ia + 0.5, ib + 0.5
    for k in range(3):
        na = -(pb[:, (k + 1) % 3] - pb[:, k])
        nb = pa[:, (k + 1) % 3] - pa[:, k]
        on_edge = na * pa[:, k] + nb * pb[:, k]
        off_edge = na * pa[:, (k + 2) % 3] + nb * pb[:, (k + 2) % 3]
        low, high, reach = np.minimum(on_edge, off_edge), np.maximum(on_edge, off_edge), 0.5 * (np.abs(na) + np.abs(nb))
        centre = na[owner] * centre_a + nb[owner] * centre_b
        keep &= (low[owner] <= centre + reach[owner]) & (high[owner] >= centre - reach[owner])
    owner, ia, ib = owner[keep], ia[keep], ib[keep]
    n = normal[owner]
    offset = np.einsum("ij,ij->i", n, tris[owner, 0])  # plane: n . x = offset
    # the plane's d-coordinate over the column's square [ia, ia+1] x [ib, ib+1]
    base = (offset - n[:, a] * ia - n[:, b] * ib) / n[:, d]
    da, db = -n[:, a] / n[:, d], -n[:, b] / n[:, d]
    low = base + np.minimum(da, 0) + np.minimum(db, 0)
    high = base + np.maximum(da, 0) + np.maximum(db, 0)
    k_lo = np.maximum(np.floor(low).astype(np.int64), lo_c[owner, d])
    k_hi = np.minimum(np.floor(high).astype(np.int64), hi_c[owner, d])
    layers = np.maximum(k_hi - k_lo + 1, 0)
    cand, layer = _repeat(layers)
    if not len(cand):
        return
    voxel = np.empty((len(cand), 3), dtype=np.int64)
    voxel[:, a], voxel[:, b], voxel[:, d] = ia[cand], ib[cand], k_lo[cand] + layer
    hit = _overlaps(tris[owner[cand]], voxel)
    voxel = voxel[hit]
    out[(voxel[:, 0] * shape[1] + voxel[:, 1]) * shape[2] + voxel[:, 2]] = True


def surface_points(triangles: np.ndarray, step: float) -> np.ndarray:
    """Points ``[S, 3]`` on triangles ``[T, 3, 3]``, every point of a triangle within about ``step`` of one.

    Per triangle a square lattice of cell ``step`` in its own plane (axes along its longest
    edge and across it), kept where it falls inside, plus points every ``step`` along its edges;
    about ``area / step**2 + perimeter / step`` points, slivers included.
    """
    tri = np.asarray(triangles, dtype=np.float64)
    lengths = np.linalg.norm(np.roll(tri, -1, axis=1) - tri, axis=2)
    first = lengths.argmax(1)  # longest edge: corner k -> k + 1
    rows = np.arange(len(tri))
    a, b, c = tri[rows, first], tri[rows, (first + 1) % 3], tri[rows, (first + 2) % 3]
    base = lengths[rows, first]
    keep = base > 0
    a, b, c, base = a[keep], b[keep], c[keep], base[keep]
    u = (b - a) / base[:, None]
    height_vec = (c - a) - np.einsum("ij,ij->i", c - a, u)[:, None] * u
    height = np.linalg.norm(height_vec, axis=1)
    w = height_vec / np.maximum(height, 1e-300)[:, None]
    apex = np.einsum("ij,ij->i", c - a, u)  # in [0, base]: the longest edge is the base
    nu = np.floor(base / step).astype(np.int64) + 1
    nw = np.floor(height / step).astype(np.int64) + 1
    owner, local = _repeat(nu * nw)
    pu = step * (local % nu[owner])
    pw = step * (local // nu[owner])
    # inside: below both sides meeting at the apex (apex_u, height)
    h, x0 = height[owner], apex[owner]
    left = pw * x0 <= pu * h + 1e-12
    right = pw * (base[owner] - x0) <= (base[owner] - pu) * h + 1e-12
    inside = left & right
    owner, pu, pw = owner[inside], pu[inside], pw[inside]
    points = [a[owner] + pu[:, None] * u[owner] + pw[:, None] * w[owner]]
    for p, q in ((a, b), (b, c), (c, a)):
        n = np.ceil(np.linalg.norm(q - p, axis=1) / step).astype(np.int64) + 1
        own, k = _repeat(n)
        t = k / np.maximum(n[own] - 1, 1)
        points.append(p[own] + t[:, None] * (q - p)[own])
    return np.concatenate(points)
