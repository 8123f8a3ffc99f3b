"""CHI3D fixture: ``chi3d/train/<subject>/smplx/<action>.json`` as read by the official toolbox
(sminchisescu-research/imar_vision_datasets_tools ``util/dataset_util.py``): one JSON per action
holding both persons (leading person axis: 0 = w_markers, 1 = wo_markers), SMPL-X parameters as
rotation matrices (``global_orient`` [P,T,1,3,3], ``body_pose`` [P,T,21,3,3], hands [P,T,15,3,3],
jaw/eyes [P,T,1,3,3]), ``transl`` [P,T,3] metres in the z-up world, per-frame ``betas``/``expression``
[P,T,10]; file names with spaces. Also ``camera_parameters/<cam>/<action>.json`` and
``joints3d_25/<action>.json`` beside it (not read). The second source is a legacy one-person file
(downloads before mid-2023). Neutral model (no gender stored); 50 fps (unconfirmed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mob_builder.rotations import axis_angle_to_matrix
from tests.corpus_fixtures import CorpusFixture, Reference, walking_reference

CAMERAS = ("50591643", "58860488", "60457274", "65906101")


def references(rng: np.random.Generator) -> list[list[Reference]]:
    pair = [walking_reference(rng, 50.0, 30, "neutral", 10, start=(0.0, 0.0)),
            walking_reference(rng, 50.0, 30, "neutral", 10, start=(1.0, 0.3))]
    legacy = [walking_reference(rng, 50.0, 20, "neutral", 10)]
    return [pair, legacy]


def _params(refs: list[Reference], body_joints: int = 21) -> dict:
    def person(ref: Reference) -> dict:
        t = ref.num_frames
        eye = np.broadcast_to(np.eye(3), (t, 1, 3, 3))
        return {
            "transl": ref.transl,
            "global_orient": ref.orient_matrices()[:, None],
            "body_pose": axis_angle_to_matrix(ref.body_pose)[:, :body_joints],
            "left_hand_pose": axis_angle_to_matrix(ref.hand_pose[:, :15]),
            "right_hand_pose": axis_angle_to_matrix(ref.hand_pose[:, 15:]),
            "jaw_pose": eye, "leye_pose": eye, "reye_pose": eye,
            "betas": np.tile(ref.betas, (t, 1)),
            "expression": np.zeros((t, 10)),
        }

    people = [person(r) for r in refs]
    return {key: [np.asarray(p[key]).tolist() for p in people] for key in people[0]}


def _write_action(root: Path, subject: str, action: str, refs: list[Reference], drop: str | None = None,
                  body_joints: int = 21) -> Path:
    base = root / "train" / subject
    params = _params(refs, body_joints)
    if drop:
        del params[drop]
    path = base / "smplx" / f"{action}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(params))
    t, p = refs[0].num_frames, len(refs)
    joints = base / "joints3d_25" / f"{action}.json"
    joints.parent.mkdir(parents=True, exist_ok=True)
    joints.write_text(json.dumps({"joints3d_25": np.zeros((p, t, 25, 3)).tolist()}))
    for cam in CAMERAS[:1]:
        camera = base / "camera_parameters" / cam / f"{action}.json"
        camera.parent.mkdir(parents=True, exist_ok=True)
        camera.write_text(json.dumps({
            "extrinsics": {"R": np.eye(3).tolist(), "T": [[0.0, -3.0, 1.2]]},
            "intrinsics_wo_distortion": {"f": [1145.0, 1144.0], "c": [514.9, 501.9]},
            "intrinsics_w_distortion": {"f": [1145.0, 1144.0], "c": [514.9, 501.9], "k": [-0.2, 0.2, -0.001],
                                        "p": [-0.0002, -0.0001]}}))
    return path


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    return [_write_action(root, "s02", "Grab 4", refs[0]), _write_action(root, "s03", "Push 2", refs[1])]


def _bad_refs(seed: int) -> list[Reference]:
    rng = np.random.default_rng(seed)
    return [walking_reference(rng, 50.0, 12, "neutral"), walking_reference(rng, 50.0, 12, "neutral", start=(1, 0))]


def _bad_missing_key(root: Path) -> Path:
    return _write_action(root, "s04", "Hug 1", _bad_refs(1), drop="global_orient")


def _bad_shape(root: Path) -> Path:
    return _write_action(root, "s04", "Kick 3", _bad_refs(2), body_joints=20)


def _bad_truncated(root: Path) -> Path:
    path = _write_action(root, "s04", "Posing 1", _bad_refs(3))
    path.write_bytes(path.read_bytes()[:1000])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'global_orient'"),
    "wrong_shape": (_bad_shape, "body_pose[0] must be [12, 21, 3, 3]"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="chi3d",
    references=references,
    write=write,
    bad=BAD,
    persons=(2, 1),  # Grab 4 holds both persons, Push 2 is a legacy one-person file
    gender_stored=False,
)
