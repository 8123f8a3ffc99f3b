"""AMASS fixture: ``<archive>/<subject>/<take>_poses.npz`` as released (SMPL+H G: keys and dtypes as
in the real files in ../shared, gender as bytes like ``dmpl_female_120fps.npz``) beside a
``shape.npz``, and a SMPL-X N take ``<take>_stageii.npz`` with the ``<gender>_stagei.npz`` beside it,
both as MoSh++ writes them (:func:`mosh_amass_npz`)."""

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


def mosh_amass_npz(folder: Path, name: str, ref: Reference, frame=np.eye(3), v_template: bool = False
                   ) -> tuple[Path, Path]:
    """What MoSh++'s ``MoSh.load_as_amass_npz(..., stageii_npz_fname)`` writes (``nghorbani/moshpp``
    ``mosh_head.py``): the take ``<name>.npz`` and, beside it, ``<gender>_stagei.npz``, each an
    ``np.savez`` of a dict (so ``markers_latent_vids``, a dict, is a pickled object array and
    ``gender`` a str array). ``frame``: world -> the file's frame (CIRCLE's is y-up);
    ``v_template``: a fit to a personal template (no betas stored)."""
    folder.mkdir(parents=True, exist_ok=True)
    orient, transl = ref.transformed(frame)
    t = ref.num_frames
    fullpose = np.concatenate([orient, ref.body_pose.reshape(t, 63), np.zeros((t, 9)),
                               ref.hand_pose.reshape(t, 90)], axis=1)  # SMPL-X: root, body, jaw, eyes, hands
    labels = ["C7", "CLAV", "LFHD", "RFHD", "STRN"]
    data = {
        "gender": ref.gender, "surface_model_type": "smplx",
        "mocap_frame_rate": ref.fps, "mocap_time_length": t / ref.fps,
        "markers_latent": np.random.default_rng(0).normal(size=(len(labels), 3)),
        "latent_labels": labels,
        "markers_latent_vids": {label: 100 + i for i, label in enumerate(labels)},
        "trans": transl, "poses": fullpose,
    }
    if v_template:
        data["v_template"] = np.zeros((10475, 3))
    else:
        data["betas"], data["num_betas"] = ref.betas, len(ref.betas)
    # turn_fullpose_into_parts (moshpp/tools/run_tools.py) for SMPL-X
    data.update(root_orient=fullpose[:, :3], pose_body=fullpose[:, 3:66], pose_jaw=fullpose[:, 66:69],
                pose_eye=fullpose[:, 69:75], pose_hand=fullpose[:, 75:])
    take = folder / f"{name}.npz"
    np.savez(take, **data)
    stagei = folder / f"{ref.gender}_stagei.npz"
    np.savez(stagei, **{k: v for k, v in data.items() if k in ("gender", "surface_model_type", "markers_latent",
                                                                 "latent_labels", "markers_latent_vids", "betas",
                                                                 "v_template")})
    return take, stagei


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    a = _write(root / "CMU" / "01" / "01_01_poses.npz", refs[0][0], 156, "mocap_framerate",
               refs[0][0].gender.encode())
    b, _ = mosh_amass_npz(root / "BMLrub" / "rub001", "walk_stageii", refs[1][0])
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
    skipped=("shape.npz", "male_stagei.npz"),  # SMPL+H G body shape, MoSh++ stage-I: no motion
)
