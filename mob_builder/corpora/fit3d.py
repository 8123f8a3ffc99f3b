"""Fit3D (Fieraru et al., CVPR 2021, "AIFit"): SMPL-X fits of 47 fitness exercises captured
with markerless multi-camera mocap, one subject per file.

Format followed: the IMAR lab datasets' layout and loader, ``sminchisescu-research/
imar_vision_datasets_tools`` ``util/dataset_util.py`` (``read_data``: ``<root>/fit3d/<subset>/
<subject>/smplx/<action>.json``) and ``util/smplx_util.py`` (``SMPLXHelper``:
``smplx.build_layer(model_type='smplx', gender='neutral')``, parameters used as is in the
world frame), confirmed by issue #11 and ``open-mmlab/mmhuman3d``
``mmhuman3d/data/data_converters/sminchisescu.py``. Each json holds nested float lists:

* ``global_orient`` [T,1,3,3], ``body_pose`` [T,21,3,3], ``left_hand_pose`` /
  ``right_hand_pose`` [T,15,3,3] **rotation matrices** (full hands, no PCA; ``SMPLXLayer`` adds
  no hand mean, so they are flat-hand-mean), ``jaw_pose`` / ``leye_pose`` / ``reye_pose``
  [T,1,3,3] (dropped), ``expression`` [T,10] (dropped);
* ``transl`` [T,3] metres (implied: same units as the cameras); ``betas`` [T,10] per frame
  (we keep the mean; ``meta["betas_spread"]`` is the largest per-coefficient deviation).

Only ``train/`` has SMPL-X ground truth (``test/`` ships none). SMPL-X neutral, no gender key.

**World frame (unconfirmed).** The files are in the mocap world (the toolbox renders them with
``vertices_in_world=True`` through the camera extrinsics). No source states its up axis; we take
it as z-up like CHI3D's (same lab, capture system and format; BUDDI's CHI3D loader rotates +z to
the camera's -y), so the parameters are used unchanged. ``meta["body_up"]`` is the mean direction
of the pelvis' up axis in that frame, and a sequence whose body is not upright in it fails
(:func:`~.common.check_upright`, the threshold every adapter shares, naming where its up axis
points).

**Frame rate (unconfirmed).** Not stored or stated in the toolbox; a third-party Fit3D loader
defaults to 50 fps (the paper's capture rate as remembered, not verified):
:attr:`Fit3dAdapter.native_fps` = 50.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, guarded_read, register_corpus
from mob_builder.corpora.common import (
    check_upright,
    frames_array,
    mean_betas,
    require,
    rotmats_to_axis_angle,
)
from mob_builder.errors import SkippedSource, SourceError
from mob_builder.motion import MotionSequence
from mob_builder.rotations import axis_angle_to_matrix

#: Joints per rotation key (each value is [T, joints, 3, 3]).
ROTATION_KEYS = {"global_orient": 1, "body_pose": 21, "left_hand_pose": 15, "right_hand_pose": 15}


def rotation_frames(data: dict, key: str, path: Path) -> np.ndarray:
    """``data[key]`` as ``[T, J, 3]`` axis-angle, from ``[T, J, 3, 3]`` (or ``[T, 3, 3]`` for J = 1)."""
    joints = ROTATION_KEYS[key]
    value = require(data, key, path)
    array = frames_array(value, path, key)
    if joints == 1 and array.ndim == 3:
        array = array[:, None]
    if array.ndim != 4 or array.shape[1:] != (joints, 3, 3):
        hint = " (a leading person axis? that is CHI3D's two-person layout)" if array.ndim == 5 else ""
        raise SourceError(path, f"{key} must be [T, {joints}, 3, 3] rotation matrices, got shape "
                                f"{list(array.shape)}{hint}")
    return rotmats_to_axis_angle(array, str(path))


@register_corpus
class Fit3dAdapter(CorpusAdapter):
    name = "fit3d"
    family = "smplx"
    native_fps = 50.0  # unconfirmed: not stored; a third-party loader's default
    up_axis = "z"  # unconfirmed: mocap world, taken as z-up like CHI3D's
    # the corpus root is the fit3d/ folder (train/<subject>/smplx/<action>.json), or the folder above it
    patterns = ("*/*/smplx/*.json", "fit3d/*/*/smplx/*.json")
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        def load() -> object:
            with open(path, encoding="utf-8") as handle:
                return json.load(handle)

        data = guarded_read(path, load)
        if not isinstance(data, dict):
            raise SourceError(path, f"expected a JSON object of SMPL-X parameters, got {type(data).__name__}")
        if np.size(require(data, "transl", path)) == 0:
            raise SkippedSource(path, "no frames (transl is empty)")
        rotations = {key: rotation_frames(data, key, path) for key in ROTATION_KEYS}
        transl = frames_array(data["transl"], path, "transl", 3)
        betas = frames_array(require(data, "betas", path), path, "betas")
        count = transl.shape[0]
        for key, value in rotations.items():
            if value.shape[0] != count:
                raise SourceError(path, f"frame counts differ: transl {count}, {key} {value.shape[0]}")
        betas, spread = mean_betas(betas, count, path)
        poses = np.concatenate([rotations[key] for key in ROTATION_KEYS], axis=1)  # [T, 52, 3]
        body_up = axis_angle_to_matrix(rotations["global_orient"][:, 0])[:, :, 1].mean(axis=0)
        fps = float(self.native_fps)
        seq = self.sequence(
            path, root,
            poses=poses,
            trans=transl,
            betas=betas,
            gender="neutral",  # SMPLX_NEUTRAL (smplx_util.py); no gender stored
            meta={"source_fps": fps, "fps_assumed": True, "betas_spread": spread,
                  "body_up": [round(float(v), 4) for v in body_up]},
        )
        seq.meta["upright_z"] = check_upright(seq, path, self.name, "assumed z like CHI3D's (unconfirmed)")
        return [seq]
