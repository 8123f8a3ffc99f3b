"""Scene meshes as released: loading (units, up axis, many-node scenes) and the repairs they need.

A :class:`SceneMesh` is a triangle mesh in the world frame (metres, z up): ``vertices [V, 3]``
float64, ``faces [F, 3]`` int64 and ``part [F]`` int64, the connected part (component sharing
vertices) each face belongs to. Released furniture and room meshes are rarely clean closed
surfaces: texture seams split vertices, many are **double-sided** (every face has a reversed
twin, so every winding number is 0), they have holes, and single parts are released
**inside-out** (faces pointing inward). :func:`clean_mesh` merges vertices, drops degenerate
and duplicate faces (reversed twins included), labels parts and turns every part whose signed
volume (about its own centroid) is negative outward, which is what taking the winding number
in absolute value per part means (:mod:`mob_builder.scene.winding`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mob_builder.rotations import Y_UP_TO_Z_UP
from mob_builder.scene.base import SceneError

log = logging.getLogger(__name__)

#: Length of one file unit in metres.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: Up axes a file may use; ``y`` is turned to the z-up world by +90 degrees about x.
UP_AXES = ("z", "y")
#: Largest extent (m) a scene may have: more almost always means wrong units (mm read as m).
MAX_EXTENT_M = 1000.0
#: Largest mesh read (faces), so that a hostile file cannot exhaust memory downstream.
MAX_FACES = 20_000_000
#: Faces probed per closed part with non-manifold or inconsistent edges (its largest; :func:`check_manifold`).
PROBE_FACES = 256
#: Such closed parts probed per mesh (the largest by area); the rest count as arbitrary, so a
#: file of many small broken parts costs at most this many winding-number calls.
MAX_PROBED_PARTS = 256
#: Largest share of a mesh's surface area that arbitrary parts may hold (:func:`check_manifold`):
#: beyond it little of the mesh would fill reliably. (SAMP's straight chair: its seat, 50 %.)
MAX_ARBITRARY = 0.75
#: How near an integer (0 outside, 1 inside) a clean winding number is beside a face.
NEAR_INTEGER = 0.1
#: Suffixes read as meshes (trimesh's loaders).
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")


class SceneMeshError(SceneError):
    """A mesh that cannot be used as a scene; the message names the file and the problem."""


@dataclass
class SceneMesh:
    """Triangles in the world frame: ``vertices [V, 3]`` float64 m (z up), ``faces [F, 3]`` int64,
    ``part [F]`` int64 (connected part of each face, filled by :func:`clean_mesh`)."""

    vertices: np.ndarray
    faces: np.ndarray
    name: str = ""
    part: np.ndarray | None = None
    #: What cleaning did: merged vertices, dropped faces, flipped parts, open edges.
    notes: dict = field(default_factory=dict)

    @property
    def bounds(self) -> np.ndarray:
        """``[2, 3]`` min and max corner (m) of the vertices the faces use."""
        used = self.vertices[np.unique(self.faces)] if len(self.faces) else self.vertices
        return np.stack([used.min(0), used.max(0)])

    def transformed(self, rotation: np.ndarray | None = None, translation=None) -> SceneMesh:
        """A copy with vertices ``rotation @ v + translation`` (rotation [3, 3], translation [3] m)."""
        vertices = self.vertices
        if rotation is not None:
            vertices = vertices @ np.asarray(rotation, dtype=np.float64).T
        if translation is not None:
            vertices = vertices + np.asarray(translation, dtype=np.float64)
        return SceneMesh(vertices, self.faces, self.name, self.part, dict(self.notes))


def concatenate(meshes: list[SceneMesh], name: str = "") -> SceneMesh:
    """One mesh of several (parts are renumbered so that they stay distinct)."""
    offset, part_offset, vertices, faces, parts = 0, 0, [], [], []
    for mesh in meshes:
        vertices.append(mesh.vertices)
        faces.append(mesh.faces + offset)
        part = mesh.part if mesh.part is not None else np.zeros(len(mesh.faces), dtype=np.int64)
        parts.append(part + part_offset)
        offset += len(mesh.vertices)
        part_offset += int(part.max()) + 1 if len(part) else 0
    if not meshes:
        return SceneMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), name, np.zeros(0, dtype=np.int64))
    return SceneMesh(np.concatenate(vertices), np.concatenate(faces), name, np.concatenate(parts))


def load_mesh(path: str | os.PathLike, units: str = "m", up: str = "z", max_faces: int = MAX_FACES) -> SceneMesh:
    """A mesh file (obj, glb/gltf scenes with many nodes, ply, stl, off) in the z-up metre world.

    ``units``: the file's length unit (``m``, ``cm``, ``mm``); ``up``: its up axis (``z`` or
    ``y``). Node transforms of glb/gltf scenes are applied. Raises :class:`SceneMeshError`
    naming the file for an unreadable, empty, point-only or non-finite file, or one whose
    extent exceeds :data:`MAX_EXTENT_M` (wrong units?). The mesh is not cleaned: see
    :func:`clean_mesh`.
    """
    import trimesh

    path = Path(path)
    if units not in UNITS:
        raise SceneMeshError(f"{path}: units {units!r} is not one of {sorted(UNITS)}")
    if up not in UP_AXES:
        raise SceneMeshError(f"{path}: up axis {up!r} is not one of {list(UP_AXES)}")
    if not path.is_file():
        raise SceneMeshError(f"{path}: no such mesh file")
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many types for damaged files; all mean "unreadable"
        raise SceneMeshError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
        loaded = trimesh.util.concatenate(meshes) if meshes else None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        what = type(loaded).__name__ if loaded is not None else "nothing"
        raise SceneMeshError(f"{path}: holds no triangles (read {what}); a point cloud is read as points")
    if len(loaded.faces) > max_faces:
        raise SceneMeshError(f"{path}: {len(loaded.faces):,} faces (limit {max_faces:,})")
    vertices = np.asarray(loaded.vertices, dtype=np.float64) * UNITS[units]
    faces = np.asarray(loaded.faces, dtype=np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise SceneMeshError(f"{path}: faces index vertices outside 0..{len(vertices) - 1}")
    if up == "y":
        vertices = vertices @ Y_UP_TO_Z_UP.T
    mesh = SceneMesh(vertices, faces, name=path.stem)
    check_mesh(mesh, str(path))
    return mesh


def check_mesh(mesh: SceneMesh, where: str) -> None:
    """Raise :class:`SceneMeshError` (naming ``where``) for non-finite or enormous geometry."""
    if len(mesh.faces) == 0:
        raise SceneMeshError(f"{where}: the mesh has no faces")
    used = mesh.vertices[np.unique(mesh.faces)]
    if not np.isfinite(used).all():
        raise SceneMeshError(f"{where}: vertices are not all finite (NaN or inf)")
    extent = used.max(0) - used.min(0)
    if extent.max() > MAX_EXTENT_M:
        raise SceneMeshError(f"{where}: the mesh spans {' x '.join(f'{v:.4g}' for v in extent)} m (more than "
                             f"{MAX_EXTENT_M:g} m): wrong units? (--units cm|mm)")


def clean_mesh(mesh: SceneMesh, where: str = "") -> SceneMesh:
    """Merged vertices, one face per triangle, parts labelled and turned outward.

    * vertices at the same position are merged (texture seams split them);
    * faces with a repeated corner or zero area are dropped, and so is every face but the
      first of a set using the same three vertices (a double-sided mesh's reversed twins);
    * ``part``: connected components of the faces through shared vertices;
    * a part whose signed volume about its own centroid is negative is inside-out and its
      faces are reversed, so that every part counts +1 inside.

    Raises :class:`SceneMeshError` when nothing with area is left (points or lines only).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    where = where or mesh.name or "mesh"
    unique, inverse = np.unique(mesh.vertices, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[mesh.faces]
    v0, v1, v2 = (unique[faces[:, k]] for k in range(3))
    doubled_area = np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1)
    scale = max(float(np.abs(unique).max()), 1.0)
    good = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2]) \
        & (doubled_area > 1e-12 * scale * scale)
    faces_kept = faces[good]
    _, first = np.unique(np.sort(faces_kept, axis=1), axis=0, return_index=True)
    faces_kept = faces_kept[np.sort(first)]
    if len(faces_kept) == 0:
        raise SceneMeshError(f"{where}: no face has area (points or lines only, or every face degenerate)")
    used, faces_kept = np.unique(faces_kept, return_inverse=True)
    faces_kept = faces_kept.reshape(-1, 3)
    vertices = unique[used]
    n = len(vertices)
    edges = np.concatenate([faces_kept[:, [0, 1]], faces_kept[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    part = label[faces_kept[:, 0]].astype(np.int64)
    # signed volume of each part about its centroid (an open part's sign does not depend on
    # where the world origin happens to be)
    centroid = np.zeros((count, 3))
    np.add.at(centroid, part, vertices[faces_kept].mean(1))
    centroid /= np.maximum(np.bincount(part, minlength=count), 1)[:, None]
    a, b, c = (vertices[faces_kept[:, k]] - centroid[part] for k in range(3))
    volume = np.bincount(part, weights=np.einsum("ij,ij->i", a, np.cross(b, c)), minlength=count) / 6.0
    inverted = volume < 0
    flip = inverted[part]
    faces_kept[flip] = faces_kept[flip][:, ::-1]
    notes = {"merged_vertices": int(len(mesh.vertices) - n), "dropped_faces": int(len(mesh.faces) - len(faces_kept)),
             "parts": int(count), "inside_out_parts": int(inverted.sum())}
    notes.update(check_manifold(vertices, faces_kept, part, count, where))
    return SceneMesh(vertices, faces_kept, mesh.name, part, notes)


def check_manifold(vertices: np.ndarray, faces: np.ndarray, part: np.ndarray, count: int, where: str) -> dict:
    """Refuse or report edges that are not shared by two consistently oriented faces.

    The rule, per connected part of the cleaned, outward-turned mesh (``count`` parts):

    * an edge is **non-manifold** when more than two faces use it, **inconsistent** when two
      faces use it in the same direction (their orientations disagree), **open** when one does;
    * a part with non-manifold or inconsistent edges but no open edge encloses volume, so its
      generalized winding number should be an integer off its surface (0 outside, 1 inside, as
      for any closed consistently oriented surface, touching ones included). It is probed just
      in front of and just behind the centroids of its :data:`PROBE_FACES` largest faces (1e-4
      of the part's diagonal away); a face bounds a solid cleanly when both probes lie within
      :data:`NEAR_INTEGER` of an integer. A part where less than half of the probed area does
      is **arbitrary**: faces that disagree cancel, and its fill may be hollow or partial. Only
      the :data:`MAX_PROBED_PARTS` largest such parts are probed; any others count as arbitrary;
    * when arbitrary parts hold more than :data:`MAX_ARBITRARY` of the mesh's surface area, the
      mesh is refused (:class:`SceneMeshError` naming ``where``, the edge counts and what to do);
    * otherwise ONE warning line naming ``where``, the counts and the arbitrary parts is logged
      and the mesh is filled by the winding number as usual (open parts, whatever their holes,
      and double-sided or inside-out ones included).

    Returns the notes ``open_edges``, ``non_manifold_edges``, ``inconsistent_edges``,
    ``arbitrary_parts`` and ``manifold_warning`` (the line, or "").
    """
    import igl

    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    owner = np.tile(part, 3)
    key = np.sort(directed, axis=1)
    _, first, inverse, uses = np.unique(key, axis=0, return_index=True, return_inverse=True, return_counts=True)
    forward = np.bincount(inverse.reshape(-1), weights=(directed[:, 0] < directed[:, 1]), minlength=len(uses))
    edge_part = owner[first]  # faces sharing an edge share a part (parts are connected through vertices)
    non_manifold = np.bincount(edge_part, weights=uses > 2, minlength=count).astype(np.int64)
    inconsistent = np.bincount(edge_part, weights=(uses == 2) & (forward != 1), minlength=count).astype(np.int64)
    open_edges = np.bincount(edge_part, weights=uses == 1, minlength=count).astype(np.int64)
    suspect = (non_manifold > 0) | (inconsistent > 0)
    notes = {"open_edges": int(open_edges.sum()), "non_manifold_edges": int(non_manifold.sum()),
             "inconsistent_edges": int(inconsistent.sum()), "arbitrary_parts": 0, "manifold_warning": ""}
    if not suspect.any():
        return notes
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    arbitrary, arbitrary_area = [], 0.0
    order = np.argsort(part, kind="stable")  # faces grouped by part once (not one scan per part)
    bounds = np.searchsorted(part[order], np.arange(count + 1))
    part_area = np.bincount(part, weights=area, minlength=count)
    closed = np.nonzero(suspect & (open_edges == 0))[0]
    closed = closed[np.argsort(-part_area[closed], kind="stable")]
    for p in closed[MAX_PROBED_PARTS:]:  # beyond the largest ones, unprobed: counted as arbitrary
        arbitrary.append(int(p))
        arbitrary_area += float(part_area[p])
    for p in closed[:MAX_PROBED_PARTS]:
        rows = order[bounds[p]:bounds[p + 1]]
        used, local = np.unique(faces[rows], return_inverse=True)
        local = local.reshape(-1, 3).astype(np.int64)
        points = vertices[used]
        probed = rows[np.argsort(-area[rows], kind="stable")[:PROBE_FACES]]
        normal = cross[probed] / area[probed, None]
        centre = (a[probed] + b[probed] + c[probed]) / 3.0
        step = 1e-4 * float(np.linalg.norm(points.max(0) - points.min(0)))
        probes = np.concatenate([centre + step * normal, centre - step * normal])
        winding = (igl.winding_number if len(rows) <= 20_000 else igl.fast_winding_number)(points, local, probes)
        clean = (np.abs(winding - np.round(winding)) <= NEAR_INTEGER).reshape(2, -1).all(0)
        if area[probed][clean].sum() < 0.5 * area[probed].sum():
            arbitrary.append(int(p))
            arbitrary_area += float(part_area[p])
    what = []
    if non_manifold.sum():
        what.append(f"{int(non_manifold.sum()):,} non-manifold edges (used by more than two faces)")
    if inconsistent.sum():
        what.append(f"{int(inconsistent.sum()):,} inconsistently oriented edges (two faces using them the same way)")
    what = " and ".join(what)
    share = arbitrary_area / float(area.sum())
    notes["arbitrary_parts"] = len(arbitrary)
    if share > MAX_ARBITRARY:
        raise SceneMeshError(
            f"{where}: {what}; {len(arbitrary)} closed part(s) holding {share:.0%} of the surface have a winding "
            f"number far from an integer beside most of their faces (faces that disagree cancel), so their fill "
            f"would be arbitrary (more than {MAX_ARBITRARY:.0%} refused). Make every edge shared by two consistently "
            f"oriented faces (e.g. trimesh.repair.fix_winding, or 'Merge by Distance' and 'Recalculate Outside' in "
            f"Blender) and try again")
    doubt = (f"; {len(arbitrary)} closed part(s) ({share:.0%} of the surface) have a winding number far from an "
             f"integer and may fill partly" if arbitrary else "")
    notes["manifold_warning"] = (f"{where}: {what} in {int(suspect.sum())} of {count} parts; filled by the winding "
                                 f"number (|w| >= 1/2 per part){doubt}")
    log.warning("%s", notes["manifold_warning"])
    return notes
