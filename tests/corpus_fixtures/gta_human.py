"""GTA-Human fixture: the v1 release ``annotations/seq_XXXXXXXX.pkl`` (pickled dict, SMPL) and
the v2 release ``annotations/seq_XXXXXXXX/<pid>.npz`` (SMPL-X, PCA hands), keys as listed in
``caizhongang/gta-human_toolbox`` READMEs, in the OpenCV camera frame.

A static, level camera looks along the reference world's +y; the reference (z-up world) is
written in that camera's frame (x right, y down, z forward). The contract test accepts a
constant offset under 1 m only, so the camera stands close to the start of the walk (real GTA
cameras are metres away: the adapter keeps the camera at the origin). The v2 sequence has a
second person with ``is_valid_smplx`` false and no SMPL-X keys (skipped).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.corpus_fixtures import (
    WORLD_TO_Y_UP,
    Y_UP_TO_OPENCV,
    CorpusFixture,
    Reference,
    walking_reference,
    write_pickle,
)

FPS = 15.0

#: Camera (OpenCV) to z-up world: the inverse of world -> y-up -> OpenCV. No extrinsics are released,
#: so the world of a GTA-Human sequence is its camera's frame turned z-up (camera at the origin);
#: the walks start a few metres in front of it (world +y is the camera's forward axis).
CAMERA_TO_WORLD = (Y_UP_TO_OPENCV @ WORLD_TO_Y_UP).T


def references(rng: np.random.Generator) -> list[list[Reference]]:
    return [[walking_reference(rng, FPS, 30, "male", 10, start=(0.3, 3.0))],
            [walking_reference(rng, FPS, 20, "female", 10, start=(-0.5, 4.0))]]


def to_camera(ref: Reference) -> tuple[np.ndarray, np.ndarray]:
    """(global_orient, transl) of the reference in the fixture camera's OpenCV frame."""
    world_to_camera = CAMERA_TO_WORLD.T
    return ref.transformed(world_to_camera)


def _common(ref: Reference, rng: np.random.Generator) -> dict:
    n = ref.num_frames
    orient, transl = to_camera(ref)
    keypoints_2d = np.concatenate([rng.uniform(0, 1080, (n, 100, 2)), np.ones((n, 100, 1))], axis=2)
    keypoints_3d = np.concatenate([rng.normal(size=(n, 100, 3)), np.ones((n, 100, 1))], axis=2)
    return {
        "fov": 50.0, "num_frames": n, "weather": "CLEAR", "daytime": (12, 0, 0), "location_tag": "x",
        "keypoints_2d": keypoints_2d.astype(np.float32), "keypoints_3d": keypoints_3d.astype(np.float32),
        "occ": np.zeros((n, 100), np.float32), "self_occ": np.zeros((n, 100), np.float32),
        "bbox_xywh": np.tile(np.array([800.0, 300.0, 300.0, 600.0], np.float32), (n, 1)),
        "betas": np.tile(ref.betas, (n, 1)).astype(np.float32),
        "global_orient": orient.astype(np.float32), "transl": transl.astype(np.float32),
    }


def v1_annotation(ref: Reference, rng: np.random.Generator) -> dict:
    data = _common(ref, rng)
    body = np.concatenate([ref.body_pose.reshape(ref.num_frames, 63), np.zeros((ref.num_frames, 6))], axis=1)
    data.update(is_male=ref.gender == "male", body_pose=body.astype(np.float32))
    return data


def write_v1(path: Path, data: dict) -> Path:
    return write_pickle(path, data)


def _v2_npz(path: Path, data: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **{key: np.asarray(value) for key, value in data.items()})
    return path


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    rng = np.random.default_rng(11)
    a = write_v1(root / "annotations" / "seq_00000012.pkl", v1_annotation(refs[0][0], rng))
    ref = refs[1][0]
    n = ref.num_frames
    data = _common(ref, rng)
    data.update(is_male=ref.gender == "male", ped_action="walk", is_valid_smplx=True,
                body_pose=ref.body_pose.reshape(n, 63).astype(np.float32),
                left_hand_pose=rng.normal(size=(n, 24)).astype(np.float32),
                right_hand_pose=rng.normal(size=(n, 24)).astype(np.float32))
    b = _v2_npz(root / "annotations" / "seq_00087011" / "154131.npz", data)
    invalid = {key: value for key, value in _common(ref, rng).items()
               if key not in ("betas", "global_orient", "transl")}
    invalid.update(is_male=True, ped_action="stand", is_valid_smplx=False)
    _v2_npz(root / "annotations" / "seq_00087011" / "154132.npz", invalid)
    for i in range(refs[0][0].num_frames):  # the frames of the v1 sequence (placeholders)
        image = root / "images" / "seq_00000012" / f"{i:08d}.jpeg"
        image.parent.mkdir(parents=True, exist_ok=True)
        image.write_bytes(b"\xff\xd8\xff\xd9")
    return [a, b]


def _bad(root: Path, name: str, change) -> Path:
    rng = np.random.default_rng(5)
    data = v1_annotation(walking_reference(rng, FPS, 12), rng)
    change(data)
    return write_v1(root / "annotations" / name, data)


def _bad_missing_key(root: Path) -> Path:
    return _bad(root, "seq_00000901.pkl", lambda d: d.pop("transl"))


def _bad_shape(root: Path) -> Path:
    return _bad(root, "seq_00000902.pkl", lambda d: d.update(body_pose=d["body_pose"][:, :63]))


def _bad_truncated(root: Path) -> Path:
    path = _bad(root, "seq_00000903.pkl", lambda d: None)
    path.write_bytes(path.read_bytes()[:500])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'transl'"),
    "wrong_shape": (_bad_shape, "body_pose must have 69 values per frame"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="gta_human",
    references=references,
    write=write,
    bad=BAD,
    families=("smpl", "smplx"),  # v1 SMPL, v2 SMPL-X
    check_hands=False,  # v1 has no fingers; v2 stores 24 PCA coefficients per hand
    gender_stored=False,  # is_male is stored, but the fits are posed with the neutral model
    skipped=("154132.npz",),  # v2 person with is_valid_smplx = False
)
