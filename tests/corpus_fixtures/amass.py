"""AMASS fixture: ``<archive>/<subject>/<take>_poses.npz`` as released (SMPL+H G), plus a SMPL-X
``_stageii.npz`` and a ``shape.npz``. Keys and dtypes as in the real files in ../shared."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.corpus_fixtures import CorpusFixture, Reference, walking_reference


def references(rng: np.random.Generator) -> list[list[Reference]]:
    return [[walking_reference(rng, 120.0, 48, "female", 16)], [walking_reference(rng, 60.0, 24, "male", 16)]]


def _write(path: Path, ref: Reference, width: int, rate_key: str, gender: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, poses=ref.flat(width), trans=ref.transl.astype(np.float64), betas=ref.betas.astype(np.float64),
             gender=np.array(gender), **{rate_key: np.array(ref.fps)}, dmpls=np.zeros((ref.num_frames, 8)))
    return path


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    a = _write(root / "CMU" / "01" / "01_01_poses.npz", refs[0][0], 156, "mocap_framerate", refs[0][0].gender)
    b = _write(root / "BMLrub" / "rub001" / "walk_stageii.npz", refs[1][0], 165, "mocap_frame_rate",
               refs[1][0].gender.encode())
    np.savez(root / "CMU" / "01" / "shape.npz", betas=refs[0][0].betas, gender=np.array("female"))
    return [a, b]


def _bad_missing_key(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(1), 120.0, 12)
    path = _write(root / "BAD" / "s" / "notrans_poses.npz", ref, 156, "mocap_framerate", "male")
    data = dict(np.load(path))
    del data["trans"]
    np.savez(path, **data)
    return path


def _bad_rate(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(2), 120.0, 12)
    return _write(root / "BAD" / "s" / "rate_poses.npz", ref, 156, "framerate", "male")


def _bad_truncated(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(3), 120.0, 12)
    path = _write(root / "BAD" / "s" / "cut_poses.npz", ref, 156, "mocap_framerate", "male")
    path.write_bytes(path.read_bytes()[:300])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'trans'"),
    "wrong_rate": (_bad_rate, "missing frame rate"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="amass",
    references=references,
    write=write,
    bad=BAD,
    families=("smplh", "smplx"),  # SMPL+H G and SMPL-X N releases
    skipped=("shape.npz",),
)
