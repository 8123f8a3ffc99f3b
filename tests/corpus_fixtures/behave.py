"""BEHAVE fixture, both releases as shipped:

* 30 fps: ``behave-30fps-params-v1/<seq>/smpl_fit_all.npz`` (``poses`` float32 [T,156], ``betas``
  [T,10], ``trans`` [T,3], ``frame_times`` unicode ``'t0000.033'``...), ``object_fit_all.npz``
  (``angles``, ``trans``, ``frame_times``) and ``info.json``;
* per-frame keyframes (about 1 fps): ``sequences/<seq>/info.json`` and
  ``sequences/<seq>/t<SSSS.mmm>/person/fit02/person_fit.pkl`` (``pose`` (156,), ``betas`` (10,),
  ``trans`` (3,), float32). The 30 fps sequence also has per-frame keyframes, which the adapter
  must not read a second time.

Parameters are in the Kinect k1 colour-camera frame (OpenCV, y down) with the camera at the
origin. Quirk exercised: one dropped 30 fps frame (a gap in ``frame_times``; the reference holds
the slerp midpoint there)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np

from tests.corpus_fixtures import WORLD_TO_Y_UP, Y_UP_TO_OPENCV, CorpusFixture, Reference, walking_reference
from tests.corpus_fixtures.proxd import midpoint_frame

FPS = 30.0
RELEASE = "behave-30fps-params-v1"
#: z-up world -> k1 camera (OpenCV): y-up frame, then its y and z flipped (BEHAVE issue #32).
WORLD_TO_CAMERA = Y_UP_TO_OPENCV @ WORLD_TO_Y_UP


def references(rng: np.random.Generator) -> list[list[Reference]]:
    a = walking_reference(rng, FPS, 24, "male", 10, start=(0.2, 2.0))
    midpoint_frame(a, 11)  # frame 11 is missing from the npz
    b = walking_reference(rng, 1.0, 10, "female", 10, start=(0.0, 2.5))
    b.transl[:, :2] = b.transl[0, :2] + 0.3 * (b.transl[:, :2] - b.transl[0, :2])  # slow: 0.3 m per keyframe
    return [[a], [b]]


def info_json(gender: str, cat: str) -> str:
    return json.dumps({"config": "../../calibs/Date01/config", "intrinsic": "../../calibs/intrinsics", "cat": cat,
                       "gender": gender, "empty": None, "kinects": [0, 1, 2, 3], "beta": None})


def frame_time(seconds: float) -> str:
    return f"t{seconds:08.3f}"


def write_npz(root: Path, seq: str, ref: Reference, drop=(), times=None, gender=None, **edits) -> Path:
    folder = root / RELEASE / seq
    folder.mkdir(parents=True, exist_ok=True)
    orient, transl = ref.transformed(WORLD_TO_CAMERA)
    keep = [k for k in range(ref.num_frames) if k not in drop]
    poses = np.concatenate([orient, ref.body_pose.reshape(-1, 63), ref.hand_pose.reshape(-1, 90)], axis=1)[keep]
    times = np.arange(ref.num_frames) / FPS if times is None else times
    arrays = {"poses": poses.astype(np.float32), "betas": np.tile(ref.betas, (len(keep), 1)).astype(np.float32),
              "trans": transl[keep].astype(np.float32),
              "frame_times": np.array([frame_time(times[k]) for k in keep])}
    arrays.update(edits)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    path = folder / "smpl_fit_all.npz"
    np.savez(path, **arrays)
    np.savez(folder / "object_fit_all.npz", angles=np.zeros((len(keep) - 1, 3), np.float32),
             trans=np.zeros((len(keep) - 1, 3), np.float32), frame_times=arrays["frame_times"][:-1])
    (folder / "info.json").write_text(info_json(gender or ref.gender, seq.split("_")[2]))
    return path


def write_frames(root: Path, seq: str, ref: Reference, step: float = 1.0) -> Path:
    folder = root / "sequences" / seq
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "info.json").write_text(info_json(ref.gender, seq.split("_")[2]))
    orient, transl = ref.transformed(WORLD_TO_CAMERA)
    for k in range(ref.num_frames):
        fit = folder / frame_time(k * step) / "person" / "fit02"
        fit.mkdir(parents=True, exist_ok=True)
        pose = np.concatenate([orient[k], ref.body_pose[k].reshape(63), ref.hand_pose[k].reshape(90)])
        with open(fit / "person_fit.pkl", "wb") as handle:
            pickle.dump({"pose": pose.astype(np.float32), "betas": ref.betas.astype(np.float32),
                         "trans": transl[k].astype(np.float32)}, handle)
    return folder


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    a = write_npz(root, "Date01_Sub01_boxsmall_hand", refs[0][0], drop=(11,))
    # the same sequence's 1 fps keyframes (another release, not read again)
    write_frames(root, "Date01_Sub01_boxsmall_hand", walking_reference(np.random.default_rng(9), 1.0, 3, "male"))
    b = write_frames(root, "Date02_Sub02_toolbox", refs[1][0])
    return [a, b]


def _bad_missing_key(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(1), FPS, 12)
    return write_npz(root, "Date03_Sub03_chairwood_sit", ref, trans=None)


def _bad_rate(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(2), FPS, 12)
    return write_npz(root, "Date03_Sub04_boxlarge", ref, times=np.arange(12.0))


def _bad_truncated(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(3), FPS, 12)
    path = write_npz(root, "Date04_Sub05_yogaball_play", ref)
    path.write_bytes(path.read_bytes()[:400])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'trans'"),
    "wrong_rate": (_bad_rate, "not the 30 fps release"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="behave",
    references=references,
    write=write,
    bad=BAD,
)
