"""Motion occupancy (paper section 3.1): which voxels a moving body ever occupied.

A voxel is **human-occupied** if (1) it holds a vertex of any frame, or (2) its centre lies
inside any frame's mesh. The scene occupancy stored in MOB is the negation (``True`` = solid).

Containment rule: **signed crossings along z columns** (a winding number evaluated on the
grid's vertical lines). For every column of voxel centres ``(x_i, y_j)`` we find each triangle
whose xy projection covers it, the height of the crossing, and its orientation: a face whose
normal points down is where a ray going up *enters* a part (+1), a face pointing up is
where it *leaves* (-1). Summed from below, that count is the number of closed parts that
contain a point, so a centre is inside when the count is positive. This is right for the
mannequin's 29 overlapping closed parts (plain ray parity XORs the overlaps and hollows about
9 % of the body), for SMPL meshes with small self-intersections (the overlap region counts
2, still inside), and safe for meshes with holes: a column of one frame whose crossings do
not sum to zero is left to rule (1) instead of being filled wrongly; those are counted in
:attr:`MotionVoxelizer.unbalanced_columns`.

All frames of a batch are done with array operations (no Python loop over frames, faces or
voxels); frames are united through a difference array along z, so each frame's inside
intervals are exact and frames can be added in any batches.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch

from mob_builder.canonical.volumes import grid_coordinates
from mob_builder.grid import VoxelGrid


class MotionVoxelizer:
    """Accumulates human occupancy of many frames of one mesh topology on one grid.

    >>> vox = MotionVoxelizer(grid, faces)
    >>> for frames in batches: vox.add(frames)     # frames: [t, V, 3] metres, world
    >>> human = vox.result()                       # [X, Y, Z] bool, True = human-occupied
    """

    def __init__(self, grid: VoxelGrid, faces: np.ndarray, fill: bool = True) -> None:
        self.grid = grid
        self.fill = fill
        self._faces = torch.as_tensor(np.asarray(faces, dtype=np.int64))
        nx, ny, nz = grid.shape
        self._origin = torch.tensor(grid.origin, dtype=torch.float64)
        self._vertex_hits = torch.zeros(nx * ny * nz, dtype=torch.bool)
        self._inside_diff = torch.zeros(nx * ny * (nz + 1), dtype=torch.int32) if fill else None
        self.frames = 0
        self.unbalanced_columns = 0
        self.outside_vertices = 0

    #: Frames handled per array pass; small blocks keep the [t, F] temporaries in cache.
    block = 16

    def add(self, vertices: np.ndarray | torch.Tensor) -> None:
        """Add frames ``[t, V, 3]`` (metres, world) to the occupancy."""
        verts = torch.as_tensor(vertices)
        if verts.ndim == 2:
            verts = verts[None]
        for start in range(0, verts.shape[0], self.block):
            self._add_block(verts[start:start + self.block])

    def _add_block(self, verts: torch.Tensor) -> None:
        # grid coordinates, voxel i spanning [i, i+1); float32 keeps 1e-5 m at 100 m from origin
        coords = grid_coordinates(verts.to(torch.float32), self._origin.to(torch.float32), self.grid.unit,
                                  by_reciprocal=True)
        coords = coords.permute(2, 0, 1).contiguous()  # [3, t, V]
        self._mark_vertices(coords)
        if self.fill:
            self._fill_inside(coords)
        self.frames += int(verts.shape[0])

    def inside(self) -> np.ndarray:
        """Rule (2) alone: voxels whose centre is inside the mesh of some frame, ``[X, Y, Z]`` bool."""
        nx, ny, nz = self.grid.shape
        if not self.fill:
            return np.zeros(self.grid.shape, dtype=bool)
        depth = torch.cumsum(self._inside_diff.view(nx * ny, nz + 1), dim=1)[:, :nz]
        return (depth.view(nx, ny, nz) > 0).numpy()

    def result(self) -> np.ndarray:
        """Human occupancy ``[X, Y, Z]`` bool of all frames added so far (rules 1 and 2)."""
        nx, ny, nz = self.grid.shape
        return self._vertex_hits.view(nx, ny, nz).numpy() | self.inside()

    # -- rule (1): voxels holding a vertex -------------------------------------------------
    def _mark_vertices(self, coords: torch.Tensor) -> None:
        nx, ny, nz = self.grid.shape
        ix, iy, iz = (torch.floor(coords[a]).to(torch.int64).reshape(-1) for a in range(3))
        valid = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < nz)
        if not bool(valid.all()):
            self.outside_vertices += int((~valid).sum())
            ix, iy, iz = ix[valid], iy[valid], iz[valid]
        self._vertex_hits[(ix * ny + iy) * nz + iz] = True

    # -- rule (2): voxel centres inside the mesh of a frame --------------------------------
    def _fill_inside(self, coords: torch.Tensor) -> None:
        nx, ny, nz = self.grid.shape
        crossings = column_crossings(coords, self._faces, self.grid.shape)
        if crossings is None:
            return
        segment, column, step, layer = crossings
        winding = torch.cumsum(step, 0)  # running count, still summed across segments
        first = torch.ones_like(segment, dtype=torch.bool)
        first[1:] = segment[1:] != segment[:-1]
        seg_index = torch.cumsum(first.to(torch.int64), 0) - 1
        start_pos = first.nonzero(as_tuple=True)[0]
        before = (winding - step)[start_pos]  # running count before each segment
        winding = winding - before[seg_index]
        last = torch.ones_like(first)
        last[:-1] = first[1:]
        balanced = torch.zeros(start_pos.numel(), dtype=torch.bool)
        balanced[seg_index[last]] = winding[last] == 0
        self.unbalanced_columns += int((~balanced).sum())
        # an interval [layer_n, layer_n+1) is inside when the count after crossing n is > 0
        opens = (~last) & (winding > 0) & balanced[seg_index]
        begin = layer[opens]
        end = layer[opens.nonzero(as_tuple=True)[0] + 1]
        base = column[opens] * (nz + 1)
        ones = torch.ones_like(begin, dtype=torch.int32)
        self._inside_diff.index_add_(0, base + begin, ones)
        self._inside_diff.index_add_(0, base + end, -ones)



def column_crossings(coords: torch.Tensor, faces: torch.Tensor, shape: tuple[int, int, int]):
    """Where the z columns of voxel centres cross the triangles of ``t`` frames of one mesh.

    coords ``[3, t, V]`` float32 grid coordinates (voxel ``i`` spans ``[i, i + 1)``), faces
    ``[F, 3]`` int64, shape ``(X, Y, Z)``. Returns None when nothing crosses, else
    ``(segment, column, step, layer)`` tensors (step int32, the others int64) sorted by segment
    then height:
    ``segment = frame * X * Y + column``, ``column = i * Y + j``, ``step`` +1 where a ray going
    up enters a part (face pointing down) and -1 where it leaves, ``layer`` the first voxel
    centre above the crossing (clamped to ``0..Z``).
    """
    nx, ny, nz = shape
    num_vertices = coords.shape[2]
    # centre coordinates: column (i, j) and layer k sit at integer positions
    cx, cy, cz = coords[0] - 0.5, coords[1] - 0.5, coords[2] - 0.5  # each [t, V]
    # cull with integer floors per vertex: a triangle's xy box holds a column centre i
    # exactly when its corners' floors differ (up to measure-zero ties, which the strict
    # edge test below rejects anyway)
    floor_x = torch.floor(cx).to(torch.int32)
    floor_y = torch.floor(cy).to(torch.int32)
    corner = [faces[:, k] for k in range(3)]
    fx = [floor_x.index_select(1, c) for c in corner]  # 3 x [t, F]
    fy = [floor_y.index_select(1, c) for c in corner]
    lo_x = torch.minimum(torch.minimum(fx[0], fx[1]), fx[2])
    hi_x = torch.maximum(torch.maximum(fx[0], fx[1]), fx[2])
    lo_y = torch.minimum(torch.minimum(fy[0], fy[1]), fy[2])
    hi_y = torch.maximum(torch.maximum(fy[0], fy[1]), fy[2])
    covers = (hi_x > lo_x) & (hi_y > lo_y)  # [t, F]
    frame_id, face_id = covers.nonzero(as_tuple=True)
    if frame_id.numel() == 0:
        return None
    lo_i = (lo_x[frame_id, face_id] + 1).clamp_(min=0).to(torch.int64)
    hi_i = hi_x[frame_id, face_id].clamp_(max=nx - 1).to(torch.int64)
    lo_j = (lo_y[frame_id, face_id] + 1).clamp_(min=0).to(torch.int64)
    hi_j = hi_y[frame_id, face_id].clamp_(max=ny - 1).to(torch.int64)
    span_i = (hi_i - lo_i + 1).clamp_(min=0)
    span_j = (hi_j - lo_j + 1).clamp_(min=0)
    # one candidate per (triangle, covered column); almost always exactly one
    count = span_i * span_j
    owner = torch.repeat_interleave(torch.arange(count.numel()), count)
    local = torch.arange(owner.numel()) - torch.repeat_interleave(torch.cumsum(count, 0) - count, count)
    col_i = lo_i[owner] + local % span_i[owner]
    col_j = lo_j[owner] + torch.div(local, span_i[owner], rounding_mode="floor")
    frame_id = frame_id[owner]
    corners = faces[face_id[owner]]  # [C, 3]
    flat = [frame_id * num_vertices + corners[:, k] for k in range(3)]
    ax, bx, qx = (cx.reshape(-1)[f] for f in flat)
    ay, by, qy = (cy.reshape(-1)[f] for f in flat)
    px = col_i.to(torch.float32)
    py = col_j.to(torch.float32)
    # 2D edge functions: w_a is twice the signed area of (p, b, c), i.e. the side of p
    # relative to edge b->c; likewise w_b for c->a and w_c for a->b
    w_a = (bx - px) * (qy - py) - (qx - px) * (by - py)
    w_b = (qx - px) * (ay - py) - (ax - px) * (qy - py)
    w_c = (ax - px) * (by - py) - (bx - px) * (ay - py)
    area = (bx - ax) * (qy - ay) - (qx - ax) * (by - ay)  # > 0: counter-clockwise seen from +z
    orient = torch.sign(area)
    # A centre exactly on an edge (grid-aligned meshes: boxes, floors) must be counted by
    # exactly one of the two triangles sharing it, or the column's crossings no longer
    # pair up. Top-left rule on the triangle made counter-clockwise: an edge owns its
    # points if it runs downward, or horizontally toward -x.
    def owns(dx: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
        dx, dy = dx * orient, dy * orient
        return (dy < 0) | ((dy == 0) & (dx < 0))

    def covered(w: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
        w = w * orient
        return (w > 0) | ((w == 0) & owns(dx, dy))

    inside = (area != 0) & covered(w_a, qx - bx, qy - by) & covered(w_b, ax - qx, ay - qy) \
        & covered(w_c, bx - ax, by - ay)
    if not bool(inside.any()):
        return None
    keep = inside.nonzero(as_tuple=True)[0]
    w_a, w_b, w_c, area = w_a[keep], w_b[keep], w_c[keep], area[keep]
    az, bz, qz = (cz.reshape(-1)[f[keep]] for f in flat)
    height = (w_a * az + w_b * bz + w_c * qz) / area  # barycentric interpolation of z
    step = torch.where(area > 0, -1, 1).to(torch.int32)  # up-facing: leaving a part
    layer = torch.ceil(height).clamp_(0, nz).to(torch.int64)  # first centre above crossing
    column = col_i[keep] * ny + col_j[keep]
    segment = frame_id[keep] * (nx * ny) + column
    # order crossings by (frame, column), then height within each
    by_height = torch.argsort(height, stable=True)
    order = by_height[torch.argsort(segment[by_height], stable=True)]
    segment, column, step, layer = segment[order], column[order], step[order], layer[order]
    return segment, column, step, layer


def voxelize_frames(frames: Iterable[np.ndarray], faces: np.ndarray, grid: VoxelGrid,
                    fill: bool = True) -> np.ndarray:
    """Human occupancy ``[X, Y, Z]`` bool of frames given as ``[t, V, 3]`` batches (metres)."""
    vox = MotionVoxelizer(grid, faces, fill=fill)
    for batch in frames:
        vox.add(batch)
    return vox.result()


def subdivide_to_unit(vertices: np.ndarray, faces: np.ndarray, unit: float,
                      fraction: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Split triangles until every edge is at most ``fraction`` of a voxel, so that rule (1)
    marks (nearly) every voxel a large triangle passes through. Scene meshes need this; body
    meshes are already finer than the voxels (mannequin edges are about 1 cm)."""
    import trimesh.remesh

    return trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=fraction * unit, max_iter=40)
