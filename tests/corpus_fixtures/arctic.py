"""ARCTIC fixture: ``arctic_data/data`` as documented in zc-alexfan/arctic ``docs/data/data_doc.md``:
``raw_seqs/<sid>/<obj>_<action>_<NN>.smplx.npy`` (a dict saved with ``np.save``: transl, global_orient,
body_pose, jaw/leye/reye_pose, left/right_hand_pose [T,45] full axis-angle, flat hand mean), the
``.mano.npy`` dict and ``.object.npy`` [T,7] array beside it (not motion of the body) and
``meta/misc.json`` with per-subject gender. World frame z-up (assumed), metres, 30 fps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tests.corpus_fixtures import CorpusFixture, Reference, walking_reference

F = np.float32
SUBJECTS = {"s01": "male", "s05": "female"}


def references(rng: np.random.Generator) -> list[list[Reference]]:
    refs = [walking_reference(rng, 30.0, 20, "male", 10), walking_reference(rng, 30.0, 16, "female", 10)]
    for ref in refs:
        ref.betas = np.zeros(10)  # ARCTIC stores no betas
    return [[r] for r in refs]


def _smplx(path: Path, ref: Reference, hand_width: int = 45, drop: str | None = None) -> Path:
    t = ref.num_frames
    data = {
        "transl": ref.transl.astype(F),
        "global_orient": ref.global_orient.astype(F),
        "body_pose": ref.body_pose.reshape(t, 63).astype(F),
        "jaw_pose": np.zeros((t, 3), F), "leye_pose": np.zeros((t, 3), F), "reye_pose": np.zeros((t, 3), F),
        "left_hand_pose": ref.hand_pose[:, :15].reshape(t, 45)[:, :hand_width].astype(F),
        "right_hand_pose": ref.hand_pose[:, 15:].reshape(t, 45)[:, :hand_width].astype(F),
    }
    if drop:
        del data[drop]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, data)  # dict -> 0-d object array
    return path


def _companions(folder: Path, seq: str, t: int) -> None:
    def side() -> dict:
        return {"rot": np.zeros((t, 3), F), "pose": np.zeros((t, 45), F), "trans": np.zeros((t, 3), F),
                "shape": np.zeros((10,), F), "fitting_err": np.zeros((t,), F)}

    np.save(folder / f"{seq}.mano.npy", {"right": side(), "left": side()})
    obj = np.zeros((t, 7), F)
    obj[:, 4:] = [100.0, 200.0, 800.0]  # translation in millimetres
    np.save(folder / f"{seq}.object.npy", obj)


def _misc(root: Path) -> None:
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    misc = {sid: {"gender": gender, "image_size": [[2800, 2000]] + [[2000, 2800]] * 8,
                  "intris_mat": [np.eye(3).tolist()] * 8, "world2cam": [np.eye(4).tolist()] * 8, "ioi_offset": 10}
            for sid, gender in SUBJECTS.items()}
    (meta / "misc.json").write_text(json.dumps(misc))


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    _misc(root)
    out = []
    for (sid, seq), group in zip((("s01", "box_grab_01"), ("s05", "mixer_use_02")), refs):
        folder = root / "raw_seqs" / sid
        out.append(_smplx(folder / f"{seq}.smplx.npy", group[0]))
        _companions(folder, seq, group[0].num_frames)
    return out


def _bad_ref(seed: int) -> Reference:
    return walking_reference(np.random.default_rng(seed), 30.0, 12)


def _bad_missing_key(root: Path) -> Path:
    return _smplx(root / "raw_seqs" / "s01" / "ketchup_grab_01.smplx.npy", _bad_ref(1), drop="body_pose")


def _bad_shape(root: Path) -> Path:
    return _smplx(root / "raw_seqs" / "s01" / "phone_use_01.smplx.npy", _bad_ref(2), hand_width=24)


def _bad_truncated(root: Path) -> Path:
    path = _smplx(root / "raw_seqs" / "s01" / "scissors_use_02.smplx.npy", _bad_ref(3))
    path.write_bytes(path.read_bytes()[:400])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'body_pose'"),
    "wrong_shape": (_bad_shape, "left_hand_pose must have 45 values per frame"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="arctic",
    references=references,
    write=write,
    bad=BAD,
)
