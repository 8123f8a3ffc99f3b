"""PROX-D fixture: the qualitative release's ``PROXD/<rec>/results/<frame>/000.pkl`` (one pickle,
protocol 2, of float32 SMPL-X parameters per frame, in the OpenCV Kinect camera frame) and
``cam2world/<Scene>.json`` (a bare 4x4 list, T_world<-camera into the z-up scan frame).

Quirks exercised: a leading frame with a NaN fit (trimmed), a frame folder without its pkl
(interpolated: the reference holds the slerp midpoint there), the ``beta`` key variant, and the
female-subject rule (03403). Hands are PCA coefficients (not decodable without the model)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np

from mob_builder.rotations import (
    axis_angle_to_matrix,
    axis_angle_to_quat,
    quat_slerp,
    quat_to_axis_angle,
)
from tests.corpus_fixtures import CorpusFixture, Reference, walking_reference

FPS = 30.0
#: T_world<-camera per scene: a camera 1.2-1.4 m above the scan floor, tilted down, turned about z.
CAM2WORLD = {}
for _scene, _yaw, _tilt, _t in (("N0Sofa", 0.7, 0.35, (1.1, -2.3, 1.25)), ("MPH16", -2.1, 0.25, (-0.4, 1.7, 1.4))):
    _opencv_to_zup = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # x right, y down, z fwd
    _r = axis_angle_to_matrix(np.array([0.0, 0.0, _yaw])) @ axis_angle_to_matrix(np.array([-_tilt, 0.0, 0.0])) \
        @ _opencv_to_zup
    _m = np.eye(4)
    _m[:3, :3], _m[:3, 3] = _r, _t
    CAM2WORLD[_scene] = _m


def midpoint_frame(ref: Reference, k: int) -> None:
    """Overwrite frame ``k`` of ``ref`` with the slerp/lerp midpoint of frames ``k-1`` and ``k+1``
    (what an adapter interpolating a one-frame gap recovers)."""
    for name in ("global_orient", "body_pose", "hand_pose"):
        values = getattr(ref, name)
        q = axis_angle_to_quat(values[[k - 1, k + 1]])
        values[k] = quat_to_axis_angle(quat_slerp(q[0], q[1], np.full(q.shape[1:-1], 0.5)))
    ref.transl[k] = 0.5 * (ref.transl[k - 1] + ref.transl[k + 1])


def references(rng: np.random.Generator) -> list[list[Reference]]:
    a = walking_reference(rng, FPS, 20, "male", 10)
    midpoint_frame(a, 7)  # frame 7 of the recording has no 000.pkl
    b = walking_reference(rng, FPS, 14, "female", 10, start=(0.5, -0.3))
    return [[a], [b]]


def frame_name(number: int, fps: float = FPS) -> str:
    ms = int(round(number / fps * 1000)) + 29
    return f"s001_frame_{number:05d}__00.{ms // 60000:02d}.{ms // 1000 % 60:02d}.{ms % 1000:03d}"


def _params(orient, transl, body, betas, beta_key: str, rng) -> dict:
    f32 = np.float32
    return {
        "pose_embedding": rng.normal(size=(1, 32)).astype(f32),
        "camera_rotation": np.eye(3, dtype=f32)[None], "camera_translation": np.zeros((1, 3), f32),
        "betas" if beta_key == "betas" else "beta": np.asarray(betas, f32).reshape(1, 10),
        "global_orient": np.asarray(orient, f32).reshape(1, 3), "transl": np.asarray(transl, f32).reshape(1, 3),
        "left_hand_pose": rng.normal(size=(1, 12)).astype(f32), "right_hand_pose": rng.normal(size=(1, 12)).astype(f32),
        "jaw_pose": np.zeros((1, 3), f32), "leye_pose": np.zeros((1, 3), f32), "reye_pose": np.zeros((1, 3), f32),
        "expression": np.zeros((1, 10), f32), "body_pose": np.asarray(body, f32).reshape(1, 63),
    }


def write_cam2world(root: Path, scene: str) -> None:
    path = root / "cam2world" / f"{scene}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(CAM2WORLD[scene].tolist()))


def write_recording(root: Path, rec: str, ref: Reference, first: int = 1, skip=(), nan_before: bool = False,
                    beta_key: str = "betas", edit=None) -> Path:
    """``PROXD/<rec>/results/<frame>/000.pkl`` for every reference frame (frame numbers from
    ``first``); ``skip``: reference frames whose pkl is left out (folder kept); ``nan_before``:
    an extra NaN fit before the first frame; ``edit(params, k)`` mutates frame k's dict."""
    rng = np.random.default_rng(7)
    scene = rec.split("_")[0]
    write_cam2world(root, scene)
    world2cam = np.linalg.inv(CAM2WORLD[scene])
    orient, transl = ref.transformed(world2cam[:3, :3], world2cam[:3, 3])
    folder = root / "PROXD" / rec
    frames = []
    if nan_before:
        frames.append((first - 1, _params(orient[0], np.full(3, np.nan), ref.body_pose[0], ref.betas, beta_key, rng)))
    for k in range(ref.num_frames):
        params = _params(orient[k], transl[k], ref.body_pose[k], ref.betas + 0.01 * np.sin(k), beta_key, rng)
        if edit is not None:
            edit(params, k)
        frames.append((first + k, None if k in skip else params))
    for number, params in frames:
        frame_dir = folder / "results" / frame_name(number)
        frame_dir.mkdir(parents=True, exist_ok=True)
        if params is not None:
            with open(frame_dir / "000.pkl", "wb") as handle:
                pickle.dump(params, handle, protocol=2)
    return folder


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    a = write_recording(root, "N0Sofa_00145_01", refs[0][0], first=2, skip=(7,), nan_before=True)
    b = write_recording(root, "MPH16_03403_01", refs[1][0], beta_key="beta")
    return [a, b]


def _bad_missing_key(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(1), FPS, 12)
    return write_recording(root, "N0Sofa_00146_01", ref, edit=lambda p, k: p.pop("transl") if k == 4 else None)


def _bad_shape(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(2), FPS, 12)

    def edit(params, k):
        params["body_pose"] = params["body_pose"][:, :60]

    return write_recording(root, "N0Sofa_00147_01", ref, edit=edit)


def _bad_truncated(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(3), FPS, 12)
    folder = write_recording(root, "N0Sofa_00148_01", ref)
    pkl = folder / "results" / frame_name(5) / "000.pkl"
    pkl.write_bytes(pkl.read_bytes()[:200])
    return folder


def _bad_missing_frames(root: Path) -> Path:
    ref = walking_reference(np.random.default_rng(4), FPS, 12)

    def edit(params, k):
        if k % 3:
            params["transl"][:] = np.nan

    return write_recording(root, "N0Sofa_00149_01", ref, edit=edit)


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'transl'"),
    "wrong_shape": (_bad_shape, "body_pose must have 63 values per frame"),
    "truncated": (_bad_truncated, "cannot read file"),
    "too_many_missing": (_bad_missing_frames, "too many missing frames"),
}


FIXTURE = CorpusFixture(
    corpus="proxd",
    references=references,
    write=write,
    bad=BAD,
    check_hands=False,  # 12 PCA coefficients per hand
)
