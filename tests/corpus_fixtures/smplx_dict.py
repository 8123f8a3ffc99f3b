"""Generic SMPL-X dict fixture, laid out like the TRUMANS toolkit's motion pickles (y-up,
``global_orient``/``body_pose``/hand poses/``jaw_pose``/``expression``/``transl``, empty ``betas``,
``gender`` the string "None", no frame rate stored), plus one file that stores ``fps``."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from tests.corpus_fixtures import WORLD_TO_Y_UP, CorpusFixture, Reference, walking_reference, write_pickle


def references(rng: np.random.Generator) -> list[list[Reference]]:
    a = walking_reference(rng, 30.0, 30, "neutral", 0)
    b = walking_reference(rng, 60.0, 40, "neutral", 0)
    return [[a], [b]]


def _dump(path: Path, ref: Reference, fps_key: bool) -> Path:
    to_y_up = WORLD_TO_Y_UP  # z-up world -> the file's y-up frame
    orient, transl = ref.transformed(to_y_up)
    t = ref.num_frames
    data = {
        "betas": np.zeros(0, np.float32),
        "global_orient": orient.astype(np.float32),
        "body_pose": ref.body_pose.reshape(t, 63).astype(np.float32),
        "left_hand_pose": ref.hand_pose[:, :15].reshape(t, 45).astype(np.float32),
        "right_hand_pose": ref.hand_pose[:, 15:].reshape(t, 45).astype(np.float32),
        "jaw_pose": np.zeros((t, 3), np.float32),
        "expression": np.zeros((t, 10), np.float32),
        "transl": transl.astype(np.float32),
        "start_losses": np.zeros(t, np.float32),
        "gender": "None",
    }
    if fps_key:
        data["fps"] = np.float64(ref.fps)
    return write_pickle(path, data, protocol=pickle.DEFAULT_PROTOCOL)


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    return [_dump(root / "seq_a" / "human_pose.pkl", refs[0][0], fps_key=False),
            _dump(root / "seq_b" / "human_pose.pkl", refs[1][0], fps_key=True)]


def _bad(root: Path, name: str, change) -> Path:
    ref = walking_reference(np.random.default_rng(9), 30.0, 12, "neutral", 0)
    path = _dump(root / "bad" / name, ref, fps_key=False)
    with open(path, "rb") as handle:
        data = pickle.load(handle)
    change(data)
    return write_pickle(path, data, protocol=pickle.DEFAULT_PROTOCOL)


def _truncated(root: Path) -> Path:
    path = _bad(root, "cut.pkl", lambda d: None)
    path.write_bytes(path.read_bytes()[:200])
    return path


BAD = {
    "missing_key": (lambda root: _bad(root, "notransl.pkl", lambda d: d.pop("transl")), "missing key 'transl'"),
    "wrong_shape": (lambda root: _bad(root, "wide.pkl", lambda d: d.update(body_pose=np.zeros((12, 60)))),
                    "body_pose must have 63 values per frame"),
    "truncated": (_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="smplx_dict",
    references=references,
    write=write,
    bad=BAD,
    gender_stored=False,
    options={"up": "y"},  # the corpus-wide option the adapter is made with
)
