"""SAMP fixture: ``pkl/<name>_stageII.pkl`` MoSh stage-II pickles (protocol 2, float64 numpy) with
``pose_est_fullposes`` [T,165] (SMPL-X, z-up), ``pose_est_trans`` [T,3], ``shape_est_betas`` [16],
``mocap_framerate`` 120, MoSh extras; one file with the legacy ``ps`` dict (gender), one without
(no gender stored -> neutral). No official loader exists: keys as the third-party loaders read them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.corpus_fixtures import CorpusFixture, Reference, walking_reference, write_pickle

FPS = 120.0


def references(rng: np.random.Generator) -> list[list[Reference]]:
    return [[walking_reference(rng, FPS, 36, "male", 16)], [walking_reference(rng, FPS, 24, "neutral", 16)]]


def _data(ref: Reference, rate=FPS, ps: bool = True) -> dict:
    t = ref.num_frames
    data = {
        "pose_est_fullposes": ref.flat(165).astype(np.float64),
        "pose_est_trans": ref.transl.astype(np.float64),
        "shape_est_betas": ref.betas.astype(np.float64),
        "mocap_framerate": rate,
        "mocap_timelength": t / FPS,
        "pose_est_obmrks": np.zeros((t, 53, 3)),
        "pose_est_mrk_labels": np.array(["C7", "CLAV", "LFHD"] + [f"M{i:02d}" for i in range(50)]),
    }
    if ps:
        data["ps"] = {"gender": ref.gender, "fitting_model": "smplx"}
    return data


def _write(path: Path, data: dict) -> Path:
    return write_pickle(path, data)


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    a = _write(root / "pkl" / "chair_mo001_stageII.pkl", _data(refs[0][0]))
    b = _write(root / "pkl" / "table015_stageII.pkl", _data(refs[1][0], ps=False))
    return [a, b]


def _bad_missing_key(root: Path) -> Path:
    data = _data(walking_reference(np.random.default_rng(1), FPS, 12, num_betas=16))
    del data["pose_est_trans"]
    return _write(root / "pkl" / "chair_mo002_stageII.pkl", data)


def _bad_rate(root: Path) -> Path:
    data = _data(walking_reference(np.random.default_rng(2), FPS, 12, num_betas=16), rate=0.0)
    return _write(root / "pkl" / "chair_mo003_stageII.pkl", data)


def _bad_truncated(root: Path) -> Path:
    path = _write(root / "pkl" / "chair_mo004_stageII.pkl",
                  _data(walking_reference(np.random.default_rng(3), FPS, 12, num_betas=16)))
    path.write_bytes(path.read_bytes()[:500])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'pose_est_trans'"),
    "wrong_rate": (_bad_rate, "mocap_framerate must be one positive number"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="samp",
    references=references,
    write=write,
    bad=BAD,
)
