"""Fit3D fixture: ``train/<subject>/smplx/<action>.json`` (SMPL-X rotation matrices as nested
lists: ``global_orient`` [T,1,3,3], ``body_pose`` [T,21,3,3], hands [T,15,3,3], jaw/eyes
[T,1,3,3], ``betas`` / ``expression`` [T,10], ``transl`` [T,3]) with the sibling
``joints3d_25/<action>.json`` and ``camera_parameters/<cam>/<action>.json``, as read by
``sminchisescu-research/imar_vision_datasets_tools`` ``util/dataset_util.py``. The corpus root
is the ``fit3d/`` folder; the world is the mocap frame, taken as z-up (see the adapter).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mob_builder.rotations import axis_angle_to_matrix
from tests.corpus_fixtures import CorpusFixture, Reference, walking_reference

FPS = 50.0
CAMERA = "50591643"


def references(rng: np.random.Generator) -> list[list[Reference]]:
    return [[walking_reference(rng, FPS, 40, "neutral", 10)], [walking_reference(rng, FPS, 25, "neutral", 10)]]


def encode(ref: Reference) -> dict:
    t = ref.num_frames
    identity = np.tile(np.eye(3), (t, 1, 1, 1))
    hands = axis_angle_to_matrix(ref.hand_pose)
    return {
        "transl": ref.transl.tolist(),
        "global_orient": ref.orient_matrices()[:, None].tolist(),
        "body_pose": axis_angle_to_matrix(ref.body_pose).tolist(),
        "betas": np.tile(ref.betas, (t, 1)).tolist(),
        "left_hand_pose": hands[:, :15].tolist(),
        "right_hand_pose": hands[:, 15:].tolist(),
        "jaw_pose": identity.tolist(), "leye_pose": identity.tolist(), "reye_pose": identity.tolist(),
        "expression": np.zeros((t, 10)).tolist(),
    }


def _write(root: Path, subject: str, action: str, data: dict, num_frames: int) -> Path:
    base = root / "train" / subject
    path = base / "smplx" / f"{action}.json"
    for folder in (path.parent, base / "joints3d_25", base / "camera_parameters" / CAMERA):
        folder.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    joints = np.zeros((num_frames, 25, 3)) + np.asarray(data.get("transl", np.zeros((num_frames, 3))))[:, None]
    (base / "joints3d_25" / f"{action}.json").write_text(json.dumps({"joints3d_25": joints.tolist()}))
    camera = {"extrinsics": {"R": np.eye(3).tolist(), "T": [[0.0, 0.0, -3.0]]},
              "intrinsics_wo_distortion": {"f": [1000.0, 1000.0], "c": [450.0, 450.0]},
              "intrinsics_w_distortion": {"f": [1000.0, 1000.0], "c": [450.0, 450.0], "k": [[0.0, 0.0, 0.0]],
                                          "p": [[0.0, 0.0]]}}
    (base / "camera_parameters" / CAMERA / f"{action}.json").write_text(json.dumps(camera))
    return path


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    root.mkdir(parents=True, exist_ok=True)
    (root / "info.json").write_text("{}")
    a = _write(root, "s03", "squat", encode(refs[0][0]), refs[0][0].num_frames)
    b = _write(root, "s04", "warmup_2", encode(refs[1][0]), refs[1][0].num_frames)
    return [a, b]


def _bad(root: Path, action: str, change) -> Path:
    ref = walking_reference(np.random.default_rng(9), FPS, 12, "neutral")
    data = encode(ref)
    change(data, ref)
    return _write(root, "s05", action, data, ref.num_frames)


def _bad_missing_key(root: Path) -> Path:
    return _bad(root, "deadlift", lambda d, ref: d.pop("transl"))


def _bad_shape(root: Path) -> Path:  # axis-angle where the release has rotation matrices
    return _bad(root, "pushup", lambda d, ref: d.update(body_pose=ref.body_pose.tolist()))


def _bad_truncated(root: Path) -> Path:
    path = _bad(root, "lunge", lambda d, ref: None)
    path.write_text(path.read_text()[:1000])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'transl'"),
    "wrong_shape": (_bad_shape, "body_pose must be [T, 21, 3, 3] rotation matrices"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="fit3d",
    references=references,
    write=write,
    bad=BAD,
    gender_stored=False,  # SMPL-X neutral, no gender key
)
