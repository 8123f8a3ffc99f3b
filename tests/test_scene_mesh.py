"""Meshes as scene occupancy: against an independent winding-number reference, binvox, rotations, bad files."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from mob_builder.grid import VoxelGrid
from mob_builder.scene import SceneError
from mob_builder.scene.mesh import SceneMesh, SceneMeshError, clean_mesh, load_mesh
from mob_builder.scene.voxels import mesh_scene, voxelize_mesh

SAMP = sorted(Path(__file__).resolve().parents[2].joinpath("shared/data/scenes/samp").glob("*.obj"))
TRUMANS_PARTS = ["basin", "bed", "flower", "kitchen_chair_1", "office_chair", "sofa", "table", "wc"]
#: Objects of thin slivers, whose voxels a triangle barely enters: denser reference samples.
THIN = {"flower": 24, "office_chair": 24}


def reference_occupancy(vertices: np.ndarray, faces: np.ndarray, grid: VoxelGrid, density: int = 12) -> np.ndarray:
    """Written apart from the code under test: per connected part, libigl's fast (Barnes-Hut)
    winding number at every voxel centre of the part's box (|w| >= 1/2; the code under test takes
    exact ray crossings or libigl's exact sum), plus the voxels holding surface samples at most
    ``1 / density`` of a voxel apart on every triangle (sampled 256 triangles at a time, so the
    lattice stays in cache)."""
    import igl
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    points, inverse = np.unique(vertices, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    _, first = np.unique(np.sort(faces, 1), axis=0, return_index=True)  # one of each reversed pair
    faces = faces[np.sort(first)]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    n = len(points)
    _, label = connected_components(coo_matrix((np.ones(len(edges)), edges.T), shape=(n, n)), directed=False)
    out = np.zeros(grid.shape, dtype=bool)
    centres = grid.centres()
    origin = np.asarray(grid.origin)
    for part in np.unique(label[faces[:, 0]]):
        own = faces[label[faces[:, 0]] == part]
        corners = points[own].reshape(-1, 3)
        lo = np.clip(np.floor((corners.min(0) - origin) / grid.unit).astype(int) - 3, 0, None)
        hi = np.ceil((corners.max(0) - origin) / grid.unit).astype(int) + 3
        box = centres[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        winding = igl.fast_winding_number(points, own.astype(np.int64), box.reshape(-1, 3).astype(np.float64))
        out[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] |= (np.abs(winding) >= 0.5).reshape(box.shape[:3])
    triangles = points[faces]
    for start in range(0, len(triangles), 256):
        samples = surface_samples(triangles[start:start + 256], grid.unit / density)
        index = np.floor((samples - origin) / grid.unit).astype(int)
        index = index[((index >= 0) & (index < grid.shape)).all(1)]
        out[tuple(index.T)] = True
    return out


def surface_samples(triangles: np.ndarray, step: float) -> np.ndarray:
    """Points on triangles ``[T, 3, 3]`` no farther than ``step`` apart: a square lattice in each
    triangle's plane (cells of ``step``) kept inside it, plus the corners and points along the edges."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1 = b - a
    length = np.linalg.norm(e1, axis=1)
    keep = length > 0
    a, b, c, e1, length = a[keep], b[keep], c[keep], e1[keep], length[keep]
    u = e1 / length[:, None]
    normal = np.cross(e1, c - a)
    w = np.cross(normal, u)
    w /= np.maximum(np.linalg.norm(w, axis=1), 1e-300)[:, None]
    cu, cw = np.einsum("ij,ij->i", c - a, u), np.einsum("ij,ij->i", c - a, w)  # apex in the plane
    lo_u, hi_u = np.minimum(0, cu), np.maximum(length, cu)
    nu = np.ceil((hi_u - lo_u) / step).astype(int) + 1
    nw = np.ceil(np.abs(cw) / step).astype(int) + 1
    count = nu * nw
    owner = np.repeat(np.arange(len(count)), count)
    local = np.arange(owner.size) - np.repeat(np.cumsum(count) - count, count)
    pu = lo_u[owner] + step * (local % nu[owner])
    pw = np.sign(cw[owner]) * step * (local // nu[owner])
    # inside the triangle A = (0, 0), B = (length, 0), C = (cu, cw): the three edge functions
    L, U, W, side = length[owner], cu[owner], cw[owner], np.sign(cw[owner])
    d0 = L * pw
    d1 = (U - L) * pw - W * (pu - L)
    d2 = -U * (pw - W) + W * (pu - U)
    inside = (d0 * side >= 0) & (d1 * side >= 0) & (d2 * side >= 0)
    lattice = a[owner] + pu[:, None] * u[owner] + pw[:, None] * w[owner]
    edge_points = []
    for p, q in ((a, b), (b, c), (c, a)):
        n = np.ceil(np.linalg.norm(q - p, axis=1) / step).astype(int) + 1
        own = np.repeat(np.arange(len(n)), n)
        t = (np.arange(own.size) - np.repeat(np.cumsum(n) - n, n)) / np.maximum(n[own] - 1, 1)
        edge_points.append(p[own] + t[:, None] * (q - p)[own])
    return np.concatenate([lattice[inside]] + edge_points)


def off_lattice_grid(mesh: SceneMesh, unit: float) -> VoxelGrid:
    """A grid around the mesh whose voxel faces avoid the meshes' round coordinates (z = 0 floors)."""
    lower, upper = mesh.bounds
    origin = np.floor(lower / unit) * unit - unit * np.array([1.37, 1.21, 1.13])
    return VoxelGrid(tuple(origin), unit, tuple(np.ceil((upper - origin) / unit).astype(int) + 2))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.mark.shared
@pytest.mark.parametrize("name, up, unit", [(p.stem.split("_")[0], "z", 0.04) for p in SAMP]
                         + [(part, "y", 0.04) for part in TRUMANS_PARTS])
def test_occupancy_matches_winding_number_reference(shared, name, up, unit):
    folder = shared / "data/scenes" / ("samp" if up == "z" else "trumans_room")
    path = next(folder.glob(f"{name}*.obj")) if up == "z" else folder / f"{name}.glb"
    raw = load_mesh(path, up=up)
    grid = off_lattice_grid(raw, unit)
    ours = voxelize_mesh(clean_mesh(raw), grid)
    reference = reference_occupancy(raw.vertices, raw.faces, grid, density=THIN.get(name, 12))
    assert iou(ours, reference) >= 0.99, (name, int(ours.sum()), int(reference.sum()))


@pytest.mark.shared
def test_chair_matches_binvox_reference(shared):
    """IoU of our voxelization of trimesh's chair against its 32^3 binvox (README figure)."""
    from bench.chair_iou import chair_iou

    result = chair_iou(shared / "data/scenes/trimesh")
    assert result["iou"] >= 0.958, result


@pytest.mark.shared
def test_quarter_turns_about_z_rotate_the_occupancy_exactly(shared):
    mesh = clean_mesh(load_mesh(next((shared / "data/scenes/samp").glob("Tables_*.obj"))))
    grid = off_lattice_grid(mesh, 0.04)
    base = voxelize_mesh(mesh, grid)
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # (x, y) -> (-y, x)
    nx, ny, _ = grid.shape
    for turns in (1, 2, 3):
        rotation = np.linalg.matrix_power(quarter, turns)
        corners = np.array([grid.origin, grid.upper]) @ rotation.T
        turned = VoxelGrid(tuple(corners.min(0)), grid.unit, tuple(np.abs(rotation) @ np.array(grid.shape)))
        ours = voxelize_mesh(mesh.transformed(rotation), turned)
        np.testing.assert_array_equal(ours, np.rot90(base, k=turns, axes=(0, 1)))


def box(lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """A closed box, faces pointing outward."""
    import trimesh

    mesh = trimesh.creation.box(bounds=np.array([lower, upper], dtype=float))
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def test_inside_out_double_sided_and_open_parts_fill_like_closed_ones():
    grid = VoxelGrid((-0.013, -0.011, -0.017), 0.04, (60, 20, 20))
    v1, f1 = box([0.0, 0.0, 0.0], [0.4, 0.4, 0.4])
    v2, f2 = box([0.8, 0.0, 0.0], [1.2, 0.4, 0.4])
    v3, f3 = box([1.6, 0.0, 0.0], [2.0, 0.4, 0.4])
    # part 1 as released; part 2 inside-out; part 3 double-sided and missing its bottom (an open part)
    open_top = f3[np.abs(v3[f3][:, :, 2] - 0.0).max(1) > 1e-9]
    faces = np.concatenate([f1, f2[:, ::-1] + 8, open_top + 16, open_top[:, ::-1] + 16])
    mesh = SceneMesh(np.concatenate([v1, v2, v3]), faces)
    volume = voxelize_mesh(clean_mesh(mesh), grid)
    solid = [volume[grid_slice(grid, lo, lo + 0.4)].mean() for lo in (0.0, 0.8, 1.6)]
    assert solid == [1.0, 1.0, 1.0]
    assert not volume[grid_slice(grid, 0.48, 0.72)].any()  # the gap between parts stays free


def grid_slice(grid: VoxelGrid, x_lo: float, x_hi: float):
    """Voxels whose centres lie in x in [x_lo, x_hi] and inside the boxes' y, z range."""
    centre = lambda a, lo, hi: slice(int(np.ceil((lo - grid.origin[a]) / grid.unit - 0.5)),  # noqa: E731
                                     int(np.floor((hi - grid.origin[a]) / grid.unit - 0.5)) + 1)
    return centre(0, x_lo, x_hi), centre(1, 0.0, 0.4), centre(2, 0.0, 0.4)


def test_floor_auto_and_height(tmp_path):
    v, f = box([0.0, 0.0, 0.0], [0.4, 0.4, 0.45])  # a stool on z = 0
    scene = mesh_scene(SceneMesh(v, f, "stool"), 0.05, floor="auto", margin=0.5)
    volume, grid = scene.grid_at(0.0)
    z = grid.origin[2] + grid.unit * (np.arange(grid.shape[2]) + 0.5)
    assert volume[:, :, z < 0].all() and not volume[0, 0, z > 0.05].any()
    bare = mesh_scene(SceneMesh(v, f, "stool"), 0.05, margin=0.5)
    assert not bare.grid_at()[0][0, 0].any()  # without a floor the volume is the mesh alone
    raised = mesh_scene(SceneMesh(v, f, "stool"), 0.05, floor=0.2, margin=0.5)
    vol, g = raised.grid_at()
    zr = g.origin[2] + g.unit * (np.arange(g.shape[2]) + 0.5)
    assert vol[0, 0, zr < 0.2].all() and not vol[0, 0, zr > 0.2].any()


@pytest.mark.parametrize("content, message", [
    (b"", "holds no triangles|not a readable mesh"),
    (b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "no face has area"),
    (b"v 0 0 0\nv 2000 0 0\nv 0 1 0\nf 1 2 3\n", "spans 2000"),
    (b"\x00\x01garbage\xff" * 10, "holds no triangles|not a readable mesh"),
])
def test_bad_mesh_files_name_the_file_and_problem(tmp_path, content, message):
    path = tmp_path / "bad.obj"
    path.write_bytes(content)
    with pytest.raises(SceneMeshError, match=message) as info:
        clean_mesh(load_mesh(path), str(path))
    assert "bad.obj" in str(info.value)


def test_grid_over_the_voxel_budget_is_refused_before_allocating():
    v, f = box([0.0, 0.0, 0.0], [100.0, 100.0, 3.0])
    with pytest.raises(SceneError, match=r"hall: a .* m scene at 0.01 m is .* voxels \(limit 1,000,000\)"):
        mesh_scene(SceneMesh(v, f, "hall"), 0.01, max_voxels=1_000_000)


def cubes_sharing_an_edge(tmp_path, flip_positive: bool = False) -> Path:
    """Two closed 0.4 m cubes touching along the edge x = y = 0.4 (used by four faces once the
    vertices merge), written as an OBJ; ``flip_positive``: the faces facing +x, +y or +z reversed,
    so that each cube's faces disagree and cancel (winding number ~0 inside)."""
    va, fa = box([0.0, 0.0, 0.0], [0.4, 0.4, 0.4])
    vb, fb = box([0.4, 0.4, 0.0], [0.8, 0.8, 0.4])
    vertices, faces = np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)])
    if flip_positive:
        normal = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
        flip = (normal > 1e-9).any(1)
        faces[flip] = faces[flip][:, ::-1]
    path = tmp_path / ("bad_pair.obj" if flip_positive else "pair.obj")
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in vertices)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
    return path


def test_non_manifold_touching_parts_warn_once_and_fill(tmp_path, caplog):
    path = cubes_sharing_an_edge(tmp_path)
    with caplog.at_level(logging.WARNING, logger="mob_builder.scene.mesh"):
        mesh = clean_mesh(load_mesh(path), str(path))
    lines = [r.getMessage() for r in caplog.records if r.name == "mob_builder.scene.mesh"]
    assert len(lines) == 1, lines
    assert lines[0].startswith(str(path)) and "1 non-manifold edges" in lines[0] and "filled by the winding number" in lines[0]
    grid = VoxelGrid((-0.113, -0.121, -0.117), 0.04, (26, 26, 16))
    volume = voxelize_mesh(mesh, grid)
    c = grid.centres()
    in_z = (c[..., 2] > 0) & (c[..., 2] < 0.4)
    inside = in_z & ((((c[..., :2] > 0) & (c[..., :2] < 0.4)).all(-1)) | (((c[..., :2] > 0.4) & (c[..., :2] < 0.8)).all(-1)))
    assert volume[inside].all()  # both cubes filled
    away = in_z & (c[..., 0] > 0.5) & (c[..., 0] < 0.8) & (c[..., 1] > 0.04) & (c[..., 1] < 0.3)
    assert away.sum() > 100 and not volume[away].any()  # the free corner beside the shared edge stays free


def test_a_closed_part_whose_faces_cancel_is_refused(tmp_path):
    path = cubes_sharing_an_edge(tmp_path, flip_positive=True)
    with pytest.raises(SceneMeshError, match=r"1 non-manifold edges .* 12 inconsistently oriented edges.*"
                                             r"fill would be arbitrary.*consistently oriented") as info:
        clean_mesh(load_mesh(path), str(path))
    assert str(info.value).startswith(str(path))
