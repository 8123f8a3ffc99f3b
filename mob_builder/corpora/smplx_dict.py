"""Generic SMPL-X parameter dicts: one ``.pkl`` or ``.npz`` per sequence, as written by
``smplx``-based fitting and capture toolkits (TRUMANS, many HSI datasets).

Keys (per frame ``T``; aliases in brackets): ``global_orient`` [T,3] (``root_orient``),
``body_pose`` [T,63] or [T,21,3] (``pose_body``), optional ``left_hand_pose`` /
``right_hand_pose`` [T,45] full axis-angle (any other width is PCA: posed with the relaxed mean
hand), ``transl`` [T,3] (``trans``), optional ``betas`` [B] or [T,B] (may be empty), ``gender``
(str, bytes, ``None`` or ``"None"``: neutral), an optional frame rate (``mocap_framerate``,
``mocap_frame_rate``, ``fps``, ``framerate``). ``jaw_pose``, ``expression`` and any other key
are ignored.

Options (``mob-builder ingest DIR --corpus smplx_dict --source-up y --source-fps 30``):
``up`` the up axis of the files (``"z"`` or ``"y"``; TRUMANS is y-up), ``fps`` the frame rate
of files that store none (default 30). Not one of the paper's corpora: not mirrored unless
``--mirror``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import (
    frames_array,
    mean_betas,
    number,
    relaxed_hand_pose,
    y_up_to_z_up,
)
from mob_builder.corpora.readers import load_pickle, read_npz
from mob_builder.errors import MobError, SourceError
from mob_builder.motion import MotionSequence

RATE_KEYS = ("mocap_framerate", "mocap_frame_rate", "fps", "framerate")
ALIASES = {"global_orient": ("global_orient", "root_orient"), "body_pose": ("body_pose", "pose_body"),
           "transl": ("transl", "trans")}
#: The members of an npz that are read (expression, jaw pose and the rest are not).
NPZ_KEYS = (*(name for names in ALIASES.values() for name in names), "left_hand_pose", "right_hand_pose", "betas",
            "gender", *RATE_KEYS)


def _first(data: dict, key: str, path: Path) -> object:
    for name in ALIASES[key]:
        if name in data:
            return data[name]
    raise SourceError(path, f"missing key {key!r} (or {', '.join(ALIASES[key][1:])}); keys present: {sorted(getattr(data, 'members', data))}")


@register_corpus
class SmplxDictAdapter(CorpusAdapter):
    name = "smplx_dict"
    family = "smplx"
    native_fps = None
    up_axis = "z"
    patterns = ("**/*.pkl", "**/*.npz")
    mirror = False
    paper_corpus = False

    def __init__(self, up: str = "z", fps: float = 30.0) -> None:
        if up not in ("z", "y"):
            raise MobError(f"smplx_dict: up axis must be 'z' or 'y', got {up!r}")
        if not fps > 0:
            raise MobError(f"smplx_dict: fps must be positive, got {fps}")
        self.up, self.fps = up, float(fps)

    def options(self) -> dict:
        return {"up": self.up, "fps": self.fps}

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        path = Path(path)
        data = read_npz(path, optional=NPZ_KEYS, unwrap=True) if path.suffix == ".npz" else \
            load_pickle(path, expect=dict)
        orient = frames_array(_first(data, "global_orient", path), path, "global_orient", 3)
        body = frames_array(_first(data, "body_pose", path), path, "body_pose", 63)
        transl = frames_array(_first(data, "transl", path), path, "transl", 3)
        count = orient.shape[0]
        if body.shape[0] != count or transl.shape[0] != count:
            raise SourceError(path, f"frame counts differ: global_orient {count}, body_pose {body.shape[0]}, "
                                    f"transl {transl.shape[0]}")
        poses = np.zeros((count, 52, 3))
        poses[:, 0] = orient
        poses[:, 1:22] = body.reshape(count, 21, 3)
        hands = "relaxed mean (no hand poses)"
        if "left_hand_pose" in data and "right_hand_pose" in data:
            left, right = (np.asarray(data[k], dtype=np.float64).reshape(count, -1) for k in ("left_hand_pose", "right_hand_pose"))
            if left.shape[1] == right.shape[1] == 45:
                poses[:, 22:37], poses[:, 37:] = left.reshape(count, 15, 3), right.reshape(count, 15, 3)
                hands = "full axis-angle"
            else:
                poses[:, 22:] = relaxed_hand_pose()
                hands = f"relaxed mean ({left.shape[1]} PCA coefficients per hand cannot be decoded)"
        else:
            poses[:, 22:] = relaxed_hand_pose()
        betas = np.asarray(data.get("betas", np.zeros(0)), dtype=np.float64)
        betas, _ = mean_betas(betas.reshape(-1) if betas.ndim <= 1 else betas, count, path)
        rate = next((number(data[k], path, k) for k in RATE_KEYS if k in data), self.fps)
        gender = data.get("gender")
        seq = self.sequence(path, root, poses=poses, trans=transl, betas=betas, gender=gender, fps=rate,
                            meta={"source_fps": rate, "up": self.up, "hands": hands,
                                  "fps_stored": any(k in data for k in RATE_KEYS)})
        return [y_up_to_z_up(seq, self.rest_pelvis(seq)) if self.up == "y" else seq]
