"""EgoBody fixture: one recording with its two persons as released (official renderer layout):
``data_info_release.csv``, ``data_splits.csv``, ``calibrations/<rec>/cal_trans/kinect12_to_world/
<scene>.json`` (``{"trans": 4x4}``, master Kinect -> y-up scene frame) and per-frame pickles
``smplx_{interactee,camera_wearer}_train/<rec>/body_idx_{i}/results/frame_%05d/000.pkl`` of
float32 SMPL-X parameters (batch dim 1) in the OpenCV master-camera frame, PCA hands.

Quirks exercised: one interior frame missing for the camera wearer (interpolated: the reference
holds the midpoint there); a non-identity ``trans``."""

from __future__ import annotations

import csv
import json
import pickle
from pathlib import Path

import numpy as np

from mob_builder.rotations import axis_angle_to_matrix
from tests.corpus_fixtures import WORLD_TO_Y_UP, CorpusFixture, Reference, walking_reference
from tests.corpus_fixtures.proxd import midpoint_frame

FPS = 30.0
REC = "recording_20210911_S03_S08_01"
SCENE = "seminar_h52"
COLUMNS = ["recording_name", "body_idx_0", "body_idx_1", "body_idx_fpv", "start_frame", "end_frame", "scene_name"]


def kinect12_to_world(yaw: float = 0.9, tilt: float = 0.3, t=(0.8, 1.3, -2.1)) -> np.ndarray:
    """T_scene<-camera: y-up scene, OpenCV camera 1.3 m high, tilted down, turned about y."""
    opencv_to_yup = np.diag([1.0, -1.0, -1.0])
    m = np.eye(4)
    m[:3, :3] = axis_angle_to_matrix(np.array([0.0, yaw, 0.0])) @ axis_angle_to_matrix(np.array([-tilt, 0.0, 0.0])) \
        @ opencv_to_yup
    m[:3, 3] = t
    return m


def references(rng: np.random.Generator) -> list[list[Reference]]:
    interactee = walking_reference(rng, FPS, 16, "female", 10, start=(0.0, 0.0))
    wearer = walking_reference(rng, FPS, 16, "male", 10, start=(1.0, 0.5))
    midpoint_frame(wearer, 9)
    return [[interactee], [wearer]]


def _params(orient, transl, body, betas, rng) -> dict:
    f32 = np.float32
    return {
        "transl": np.asarray(transl, f32).reshape(1, 3), "global_orient": np.asarray(orient, f32).reshape(1, 3),
        "body_pose": np.asarray(body, f32).reshape(1, 63), "betas": np.asarray(betas, f32).reshape(1, 10),
        "left_hand_pose": rng.normal(size=(1, 12)).astype(f32), "right_hand_pose": rng.normal(size=(1, 12)).astype(f32),
        "jaw_pose": np.zeros((1, 3), f32), "leye_pose": np.zeros((1, 3), f32), "reye_pose": np.zeros((1, 3), f32),
        "expression": np.zeros((1, 10), f32),
        "pose_embedding": rng.normal(size=(1, 32)).astype(f32),
        "camera_rotation": np.eye(3, dtype=f32)[None], "camera_translation": np.zeros((1, 3), f32),
    }


def write_info(root: Path, rows: list[dict]) -> None:
    root.mkdir(parents=True, exist_ok=True)
    info = root / "data_info_release.csv"
    old = list(csv.DictReader(info.read_text().splitlines())) if info.is_file() else []
    with open(info, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(old + rows)
    names = [r["recording_name"] for r in old + rows]  # all in train
    splits = root / "data_splits.csv"
    with open(splits, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["train", "val", "test"])
        writer.writerows([[name, "", ""] for name in names])


def write_calibration(root: Path, rec: str, scene: str, matrix: np.ndarray) -> None:
    cal = root / "calibrations" / rec / "cal_trans"
    (cal / "kinect12_to_world").mkdir(parents=True, exist_ok=True)
    (cal / "kinect12_to_world" / f"{scene}.json").write_text(json.dumps({"trans": matrix.tolist()}))
    (cal / "holo_to_kinect12.json").write_text(json.dumps({"trans": np.eye(4).tolist()}))


def write_person(root: Path, rec: str, role: str, body_idx: int, ref: Reference, matrix: np.ndarray, start: int = 1,
                 skip=(), edit=None) -> Path:
    rng = np.random.default_rng(11)
    scene_to_cam = np.linalg.inv(matrix)
    world_to_scene = WORLD_TO_Y_UP  # z-up world -> y-up scene
    rotation = scene_to_cam[:3, :3] @ world_to_scene
    orient, transl = ref.transformed(rotation, scene_to_cam[:3, 3])
    folder = root / f"smplx_{role}_train" / rec / f"body_idx_{body_idx}"
    for k in range(ref.num_frames):
        params = _params(orient[k], transl[k], ref.body_pose[k], ref.betas, rng)
        if edit is not None:
            edit(params, k)
        if k in skip:
            continue
        frame = folder / "results" / f"frame_{start + k:05d}"
        frame.mkdir(parents=True, exist_ok=True)
        with open(frame / "000.pkl", "wb") as handle:
            pickle.dump(params, handle)
    return folder


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    interactee, wearer = refs[0][0], refs[1][0]
    matrix = kinect12_to_world()
    write_info(root, [{"recording_name": REC, "body_idx_0": "0 male", "body_idx_1": "1 female",
                       "body_idx_fpv": "1 female", "start_frame": 1, "end_frame": interactee.num_frames,
                       "scene_name": SCENE}])
    write_calibration(root, REC, SCENE, matrix)
    a = write_person(root, REC, "interactee", 1, interactee, matrix)
    b = write_person(root, REC, "camera_wearer", 0, wearer, matrix, skip=(9,))
    return [a, b]


def _bad_recording(root: Path, name: str, seed: int, edit=None) -> Path:
    ref = walking_reference(np.random.default_rng(seed), FPS, 12, "male")
    matrix = kinect12_to_world(yaw=-0.4)
    write_info(root, [{"recording_name": name, "body_idx_0": "0 male", "body_idx_1": "1 male",
                       "body_idx_fpv": "0 male", "start_frame": 3, "end_frame": 14, "scene_name": "cab_e"}])
    write_calibration(root, name, "cab_e", matrix)
    return write_person(root, name, "interactee", 0, ref, matrix, start=3, edit=edit)


def _bad_missing_key(root: Path) -> Path:
    return _bad_recording(root, "recording_20211004_S12_S20_01", 1,
                          edit=lambda p, k: p.pop("body_pose") if k == 6 else None)


def _bad_shape(root: Path) -> Path:
    def edit(params, k):
        params["global_orient"] = np.zeros((1, 9), np.float32)

    return _bad_recording(root, "recording_20211004_S12_S20_02", 2, edit=edit)


def _bad_truncated(root: Path) -> Path:
    folder = _bad_recording(root, "recording_20211004_S12_S20_03", 3)
    pkl = folder / "results" / "frame_00007" / "000.pkl"
    pkl.write_bytes(pkl.read_bytes()[:150])
    return folder


def _bad_missing_frames(root: Path) -> Path:
    folder = _bad_recording(root, "recording_20211004_S12_S20_04", 4)
    for number in range(4, 15):
        if number % 4:
            (folder / "results" / f"frame_{number:05d}" / "000.pkl").unlink()
    return folder


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'body_pose'"),
    "wrong_shape": (_bad_shape, "global_orient must have 3 values per frame"),
    "truncated": (_bad_truncated, "cannot read file"),
    "too_many_missing": (_bad_missing_frames, "too many missing frames"),
}


FIXTURE = CorpusFixture(
    corpus="egobody",
    references=references,
    write=write,
    bad=BAD,
    persons=1,  # each person of a recording is its own source (they share meta["capture"])
    check_hands=False,  # 12 PCA coefficients per hand
)
