"""AIST++ fixture: the annotation release (google/aistplusplus_api README, written by
``processing/run_estimate_smpl.py``): ``motions/<seq_name>.pkl`` plain pickles with
``smpl_poses`` (float32 [N,72]; one file uses the [N,24,3] form of the docs), ``smpl_trans``
(float32 [N,3], y-up world, multiplied by ``smpl_scaling``), ``smpl_scaling`` ((1,) or (1,1)),
``smpl_loss`` (float); ``ignore_list.txt`` naming one sequence that is present (skipped) and
``cameras/mapping.txt``. 60 fps, SMPL (no hands), male model, zero betas (none stored)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from tests.corpus_fixtures import WORLD_TO_Y_UP, CorpusFixture, Reference, walking_reference, write_pickle

Z_UP_TO_Y_UP = WORLD_TO_Y_UP
NAMES = ("gBR_sBM_cAll_d04_mBR0_ch01", "gJS_sFM_cAll_d02_mJS3_ch04")
IGNORED = "gLH_sBM_cAll_d16_mLH1_ch03"


def references(rng: np.random.Generator) -> list[list[Reference]]:
    refs = [walking_reference(rng, 60.0, 30, "male", 10), walking_reference(rng, 60.0, 24, "male", 10)]
    for ref in refs:
        ref.betas = np.zeros(10)
    return [[r] for r in refs]


def _pickle(root: Path, name: str, ref: Reference, scale: float, poses_3d: bool = False,
            scaling_shape: tuple = (1,), drop: str | None = None, width: int = 72) -> Path:
    orient, transl = ref.transformed(Z_UP_TO_Y_UP)
    t = ref.num_frames
    poses = np.concatenate([orient, ref.body_pose.reshape(t, 63), np.zeros((t, 6))], axis=1).astype(np.float32)
    poses = poses[:, :width]
    data = {
        "smpl_poses": poses.reshape(t, 24, 3) if poses_3d else poses,
        "smpl_trans": (transl * scale).astype(np.float32),
        "smpl_scaling": np.full(scaling_shape, scale, np.float32),
        "smpl_loss": 0.0123,
    }
    if drop:
        del data[drop]
    return write_pickle(root / "motions" / f"{name}.pkl", data, protocol=pickle.HIGHEST_PROTOCOL)


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    a = _pickle(root, NAMES[0], refs[0][0], 93.27)
    b = _pickle(root, NAMES[1], refs[1][0], 88.5, poses_3d=True, scaling_shape=(1, 1))
    _pickle(root, IGNORED, walking_reference(np.random.default_rng(9), 60.0, 12), 90.0)
    (root / "ignore_list.txt").write_text(f"gBR_sBM_cAll_d04_mBR5_ch10\n{IGNORED}\ngKR_sFM_cAll_d30_mKR5_ch20\n")
    (root / "cameras").mkdir(exist_ok=True)
    (root / "cameras" / "mapping.txt").write_text("".join(f"{n} setting1\n" for n in (*NAMES, IGNORED)))
    return [a, b]


def _bad_ref(seed: int) -> Reference:
    return walking_reference(np.random.default_rng(seed), 60.0, 12)


def _bad_missing_key(root: Path) -> Path:
    return _pickle(root, "gHO_sBM_cAll_d19_mHO0_ch01", _bad_ref(1), 92.0, drop="smpl_scaling")


def _bad_shape(root: Path) -> Path:
    return _pickle(root, "gHO_sBM_cAll_d19_mHO0_ch02", _bad_ref(2), 92.0, width=69)


def _bad_truncated(root: Path) -> Path:
    path = _pickle(root, "gHO_sBM_cAll_d19_mHO0_ch03", _bad_ref(3), 92.0)
    path.write_bytes(path.read_bytes()[:500])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'smpl_scaling'"),
    "wrong_shape": (_bad_shape, "smpl_poses must have 72 values per frame"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="aistpp",
    references=references,
    write=write,
    bad=BAD,
    check_hands=False,  # SMPL: no finger joints
    gender_stored=False,  # the adapter reports the fits' male model; nothing is stored
    skipped=(f"{IGNORED}.pkl",),
)
