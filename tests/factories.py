"""Synthetic inputs for tests: seeded, small, no licensed data.

* :func:`random_smplh_model` writes a random SMPL-H model file in the layout ``smplx`` loads.
* :func:`amass_npz` writes a motion file in AMASS's exact npz layout.
* :func:`box_mesh` / :func:`sphere_mesh` give closed, outward-oriented meshes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: SMPL-H kinematic tree (52 joints): body 0..21, left fingers 22..36, right fingers 37..51.
SMPLH_PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
    + [20, 22, 23, 20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35]
    + [21, 37, 38, 21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50]
)


def random_smplh_model(path: Path, num_betas: int = 16, seed: int = 0) -> Path:
    """Write a random but well-formed SMPL-H model file (``.npz``) that ``smplx`` can load.

    The template is a sphere-ish blob with every vertex bound to its nearest of 52 joints laid
    out like a standing person (y up); it has 16 shape components, like AMASS's SMPL-H files.
    """
    import trimesh

    rng = np.random.default_rng(seed)
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.3)  # 2,562 closed-surface vertices
    surface = mesh.vertices * np.array([1.0, 2.8, 0.6])  # ~1.7 m tall ellipsoid
    # smplx's extra-joint selector indexes SMPL-H vertex ids (up to 6,889): pad to 6,890 with
    # unreferenced vertices just inside the surface
    extra = surface[rng.integers(0, len(surface), 6890 - len(surface))] * 0.98
    v_template = np.concatenate([surface, extra])
    num_vertices = v_template.shape[0]
    joint_pos = np.zeros((52, 3))
    joint_pos[:22] = rng.uniform([-0.3, -0.8, -0.1], [0.3, 0.8, 0.1], size=(22, 3))
    joint_pos[22:] = rng.uniform([-0.3, -0.1, -0.1], [0.3, 0.1, 0.1], size=(30, 3))
    nearest = np.argmin(((v_template[:, None] - joint_pos[None]) ** 2).sum(-1), axis=1)
    weights = np.zeros((num_vertices, 52))
    weights[np.arange(num_vertices), nearest] = 1.0
    regressor = np.zeros((52, num_vertices))
    for j in range(52):
        members = np.nonzero(nearest == j)[0]
        if members.size == 0:
            members = np.argsort(((v_template - joint_pos[j]) ** 2).sum(-1))[:3]
        regressor[j, members] = 1.0 / members.size
    np.savez(
        path,
        v_template=v_template,
        f=mesh.faces.astype(np.uint32),
        shapedirs=rng.normal(scale=0.01, size=(num_vertices, 3, num_betas)),
        posedirs=rng.normal(scale=1e-4, size=(num_vertices, 3, 51 * 9)),
        J_regressor=regressor,
        weights=weights,
        kintree_table=np.stack([SMPLH_PARENTS, np.arange(52)]).astype(np.int64),
        hands_componentsl=np.eye(45),
        hands_componentsr=np.eye(45),
        hands_meanl=np.zeros(45),
        hands_meanr=np.zeros(45),
    )
    return path


def standing_poses(num_frames: int, heading: float = 0.0) -> np.ndarray:
    """``[T, 156]`` SMPL-H poses of an upright body (arms lowered) facing world angle ``heading``."""
    from mob_builder.rotations import (
        axis_angle_to_matrix,
        matrix_to_axis_angle,
        rotation_about_z,
    )

    poses = np.zeros((num_frames, 156))
    root = rotation_about_z(heading + np.pi / 2) @ axis_angle_to_matrix(np.array([np.pi / 2, 0.0, 0.0]))
    poses[:, :3] = matrix_to_axis_angle(root)
    poses[:, 16 * 3 + 2] = -1.2  # left shoulder: arm down
    poses[:, 17 * 3 + 2] = 1.2  # right shoulder
    return poses


def amass_npz(path: Path, num_frames: int = 40, fps: float = 120.0, seed: int = 0, rate_key: str = "mocap_framerate",
              gender: object = "female", walk: float = 1.0, **overrides) -> Path:
    """Write an AMASS-format motion file: an upright body walking ``walk`` metres along +x
    with small random joint motion. ``overrides`` replace or (value None) remove keys."""
    rng = np.random.default_rng(seed)
    poses = standing_poses(num_frames, heading=0.0)
    poses[:, 3:66] += rng.normal(scale=0.05, size=(num_frames, 63))
    trans = np.zeros((num_frames, 3))
    trans[:, 0] = np.linspace(0.0, walk, num_frames)
    trans[:, 2] = 0.9
    arrays = {
        "poses": poses,
        "trans": trans,
        "betas": rng.normal(scale=0.5, size=16),
        "gender": np.array(gender),
        rate_key: np.array(float(fps)),
        "dmpls": np.zeros((num_frames, 8)),
    }
    for key, value in overrides.items():
        if value is None:
            arrays.pop(key, None)
        else:
            arrays[key] = value
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return path


def box_mesh(lower=(0.0, 0.0, 0.0), upper=(1.0, 1.0, 1.0)):
    """A closed, outward-oriented axis-aligned box (trimesh.Trimesh)."""
    import trimesh

    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    box = trimesh.creation.box(extents=upper - lower)
    box.apply_translation((lower + upper) / 2)
    return box


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact generalized winding number of ``points`` [P, 3] (van Oosterom-Strackee solid angles).

    Brute force, O(P * F): the independent reference the voxelizer is tested against.
    """
    a = vertices[faces[:, 0]][None] - points[:, None]
    b = vertices[faces[:, 1]][None] - points[:, None]
    c = vertices[faces[:, 2]][None] - points[:, None]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    numerator = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    denominator = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la \
        + np.einsum("pfi,pfi->pf", c, a) * lb
    return (2.0 * np.arctan2(numerator, denominator)).sum(axis=1) / (4.0 * np.pi)


class StickBody:
    """An exactly left/right-symmetric body for tests: one closed box per bone of a symmetric
    SMPL-like skeleton, rigidly attached to its parent joint (implements ``BodyModel``)."""

    name = "stick-body"

    def __init__(self, thickness: float = 0.09) -> None:
        import trimesh

        from mob_builder.conventions import BODY_JOINT_NAMES, BODY_PARENTS

        right = {"hip": (-0.09, -0.08, 0.0), "knee": (-0.01, -0.38, 0.0), "ankle": (0.0, -0.40, -0.03),
                 "foot": (0.0, -0.06, 0.13), "collar": (-0.07, 0.10, 0.0), "shoulder": (-0.12, 0.03, 0.0),
                 "elbow": (-0.26, 0.0, 0.0), "wrist": (-0.25, 0.0, 0.0)}
        centre = {"pelvis": (0.0, 0.0, 0.0), "spine1": (0.0, 0.1, 0.0), "spine2": (0.0, 0.13, 0.0),
                  "spine3": (0.0, 0.05, 0.0), "neck": (0.0, 0.22, 0.0), "head": (0.0, 0.16, 0.03)}
        offsets = np.zeros((22, 3))
        for i, name in enumerate(BODY_JOINT_NAMES):
            if name in centre:
                offsets[i] = centre[name]
            else:
                side, part = name.split("_", 1)
                offsets[i] = np.array(right[part]) * (np.array([-1.0, 1, 1]) if side == "left" else 1.0)
        self.offsets = offsets
        self.parents = BODY_PARENTS
        pieces, owners = [], []
        for j in range(1, 22):
            vec = offsets[j]
            length = max(np.linalg.norm(vec), 1e-3)
            box = trimesh.creation.box(extents=(thickness, thickness, length + thickness))
            # align the box's z axis with the bone, centred on its midpoint, in the parent's frame
            z = vec / length
            x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
            x /= np.linalg.norm(x)
            frame = np.eye(4)
            frame[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
            frame[:3, 3] = vec / 2
            box.apply_transform(frame)
            pieces.append(box)
            owners.append(np.full(len(box.vertices), self.parents[j]))
        mesh = trimesh.util.concatenate(pieces)
        self._rest = np.asarray(mesh.vertices)
        self._faces = np.asarray(mesh.faces, dtype=np.int64)
        self._owner = np.concatenate(owners)

    def faces(self, seq):
        return self._faces

    def rest_pelvis(self, seq):
        return np.zeros(3)

    def pose(self, seq, start, stop):
        from mob_builder.body.base import PosedFrames
        from mob_builder.rotations import axis_angle_to_matrix

        local = axis_angle_to_matrix(seq.poses[start:stop, :22].astype(np.float64))
        count = local.shape[0]
        glob = np.zeros_like(local)
        joints = np.zeros((count, 22, 3))
        for j, parent in enumerate(self.parents):
            if parent < 0:
                glob[:, j] = local[:, j]
                joints[:, j] = seq.trans[start:stop]
            else:
                glob[:, j] = glob[:, parent] @ local[:, j]
                joints[:, j] = joints[:, parent] + np.einsum("tab,b->ta", glob[:, parent], self.offsets[j])
        rot = glob[:, self._owner]  # [t, V, 3, 3]
        vertices = np.einsum("tvab,vb->tva", rot, self._rest) + joints[:, self._owner]
        return PosedFrames(vertices=vertices.astype(np.float32), joints=joints.astype(np.float32))


def walk_corpus(root: Path, count: int, num_frames: int, walk=lambda i: 1.0 + 0.2 * i,
                fps=30.0) -> Path:
    """Write ``count`` AMASS-format walks under ``root`` (``S{i}/walk_{i}_poses.npz``) and return it.

    ``num_frames`` is the length at 30 fps; a walk recorded at ``fps`` (one rate for all, or one
    per walk) has ``round(num_frames * fps / 30)`` source frames, so every walk lasts
    ``num_frames / 30`` s whatever its rate. The rate key alternates between AMASS's two
    spellings (``mocap_frame_rate`` on even walks, ``mocap_framerate`` on odd ones).
    """
    rates = [float(fps)] * count if np.isscalar(fps) else [float(f) for f in fps]
    assert len(rates) == count, (rates, count)
    for i, rate in enumerate(rates):
        amass_npz(root / f"S{i}" / f"walk_{i}_poses.npz", num_frames=int(round(num_frames * rate / 30.0)), fps=rate,
                  seed=i, walk=walk(i), rate_key="mocap_framerate" if i % 2 else "mocap_frame_rate")
    return root


def walk_store(tmp_path_factory, count: int, num_frames: int, walk=lambda i: 1.0 + 0.2 * i, fps=30.0,
               windows: bool = True, **ingest_options):
    """A store of ``count`` AMASS-format walks (see :func:`walk_corpus`) built in-process, with
    training windows and statistics unless ``windows`` is False.

    ``ingest_options`` go to :func:`pipeline.ingest.ingest` (``mirror``, ``shard_size``, ...).
    Tests share the session-scoped stores of ``tests/conftest.py``; build one here only for a
    shape none of them has.
    """
    root = walk_corpus(tmp_path_factory.mktemp("corpus") / "amass", count, num_frames, walk, fps)
    out = tmp_path_factory.mktemp("store") / "mob.zarr"
    build_store(root, out, count, windows=windows, **ingest_options)
    return out


def build_store(corpus: Path, out: Path, count: int, windows: bool = True, **ingest_options) -> Path:
    """Ingest ``corpus`` (``count`` files, all expected to succeed) into ``out``; windows unless told not."""
    from pipeline.ingest import ingest
    from pipeline.windows import build_windows

    summary = ingest(corpus, out, workers=0, progress=False, **ingest_options)
    assert summary.ingested_files == count and not summary.failed, summary.failed
    if windows:
        build_windows(str(out), workers=0, progress=False)
    return out
