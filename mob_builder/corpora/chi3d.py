"""CHI3D (Fieraru et al., CVPR 2020 "Three-Dimensional Reconstruction of Human Interactions"):
two people interacting, SMPL-X fits from marker-based and markerless mocap.

Format followed: ``chi3d/<split>/<subject>/smplx/<action>.json`` (action names hold spaces,
``Grab 4.json``) as read by the official toolbox ``sminchisescu-research/imar_vision_datasets_tools``
``util/dataset_util.py`` (``read_data``: ``smplx_params[key][subj_id]``, person 0 =
``w_markers``, 1 = ``wo_markers``) with the model set up in ``util/smplx_util.py``
(``smplx.build_layer``, neutral SMPL-X, 10 betas, 10 expression). One JSON per action holds
**both** persons: every key has a leading person axis, then frames:

* ``transl`` [P,T,3] (metres, world / mocap frame);
* ``global_orient`` [P,T,1,3,3], ``body_pose`` [P,T,21,3,3], ``left_hand_pose`` /
  ``right_hand_pose`` [P,T,15,3,3], ``jaw_pose``/``leye_pose``/``reye_pose`` [P,T,1,3,3]:
  **rotation matrices** (absolute rotations as SMPLXLayer takes them, i.e. flat hand mean);
* ``betas`` [P,T,10], ``expression`` [P,T,10].

Downloads from before mid-2023 hold only one person (issue
sminchisescu-research/imar_vision_datasets_tools#5). The first release has no person axis at
all (``transl`` [T,3], ``global_orient`` [T,1,3,3], ...: read as one person, ``meta["layout"]``
says so); later files have a person axis of length 1 or 2. One MotionSequence per person (person 0, 1), gender neutral (none stored), betas
from the first frame.

Unconfirmed, and how it is handled:

* frame rate: not stored or documented; 50 fps is the rate of a third-party loader of Fit3D,
  the sister corpus in the same capture setup and format, and is used as ``native_fps``;
* up axis: z-up is inferred (BUDDI, ``muelea/buddi`` ``llib/data/preprocess/chi3d.py``, turns the
  world by ``[[1,0,0],[0,0,-1],[0,1,0]]`` into a y-down camera-like frame); nothing is rotated,
  and a person whose pelvis "up" does not on average point to world +z fails with a
  SourceError naming the axis it does point to;
* per-frame-shape keys other than ``global_orient``'s rank are inferred from the toolbox and
  BUDDI indexing; a file that does not match fails naming the key and its shape.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import (
    check_upright,
    frames_array,
    require,
    rotmats_to_axis_angle,
)
from mob_builder.corpora.readers import read_json
from mob_builder.errors import SourceError
from mob_builder.motion import MotionSequence, from_flat_poses

FPS = 50.0  # unconfirmed (Fit3D third-party loader default)
ROLES = ("w_markers", "wo_markers")
#: rotation keys read and their joints per frame, in the stored pose order
ROTATIONS = (("global_orient", 1), ("body_pose", 21), ("left_hand_pose", 15), ("right_hand_pose", 15))


def _is_frames(value: object) -> bool:
    """Whether ``value`` is a non-empty list of 3-vectors (one person's ``transl`` [T, 3])."""
    return isinstance(value, list) and bool(value) and all(
        isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v) for v in value)


def _person(value: object, person: int, path: Path, key: str) -> object:
    try:
        return value[person]
    except (TypeError, IndexError, KeyError):
        raise SourceError(path, f"{key} has no entry for person {person}") from None


@register_corpus
class Chi3dAdapter(CorpusAdapter):
    name = "chi3d"
    family = "smplx"
    native_fps = FPS
    up_axis = "z"
    patterns = ("*/*/smplx/*.json",)
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        path = Path(path)
        data = read_json(path)
        if not isinstance(data, dict):
            raise SourceError(path, f"expected a JSON object of SMPL-X parameters, got {type(data).__name__}")
        transl_all = require(data, "transl", path)
        for key, _ in ROTATIONS:
            require(data, key, path)
        layout = "[P, T, ...]"
        if _is_frames(transl_all):  # the first release: one person, no person axis
            layout = "[T, ...] (first release, one person)"
            data = {key: [value] for key, value in data.items()}
            transl_all = data["transl"]
        persons = len(transl_all) if isinstance(transl_all, list) else 0
        framed = all(_is_frames(p) for p in transl_all) if persons else False
        if persons not in (1, 2) or not framed:
            raise SourceError(path, f"transl must be [T, 3] (first release) or [persons (1 or 2), T, 3]; got "
                                    f"{persons} top-level entries{'' if framed else ' that are not [T, 3] frames'}")
        betas_all = data.get("betas")
        out = []
        for person in range(persons):
            trans = frames_array(transl_all[person], path, f"transl[{person}]", 3)
            t = trans.shape[0]
            blocks = []
            for key, joints in ROTATIONS:
                try:
                    mats = np.asarray(_person(data[key], person, path, key), dtype=np.float64)
                except (TypeError, ValueError) as exc:
                    raise SourceError(path, f"{key}[{person}] is not an array of rotation matrices: {exc}") from None
                if mats.shape != (t, joints, 3, 3):
                    raise SourceError(path, f"{key}[{person}] must be [{t}, {joints}, 3, 3] rotation matrices, "
                                            f"got shape {list(mats.shape)}")
                blocks.append(rotmats_to_axis_angle(mats, str(path)).reshape(t, joints * 3))
            betas = np.zeros(10)
            if betas_all is not None:
                frames = frames_array(_person(betas_all, person, path, "betas"), path, f"betas[{person}]")
                betas = frames.reshape(-1) if frames.ndim == 1 else frames.reshape(frames.shape[0], -1)[0]
            seq = self.sequence(
                path, root,
                poses=from_flat_poses(np.concatenate(blocks, axis=1), self.family, str(path)),  # 156 wide
                trans=trans,
                betas=betas,
                gender="neutral",
                person=person,
                meta={"role": ROLES[person], "subject": path.parent.parent.name, "action": path.stem,
                      "persons_in_file": persons, "layout": layout, "fps": "50 (unconfirmed)",
                      "up_axis": "z (inferred; checked upright)"},
            )
            seq.meta["upright_z"] = check_upright(seq, path, self.name, "inferred z")
            out.append(seq)
        return out
