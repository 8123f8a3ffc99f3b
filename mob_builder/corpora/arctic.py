"""ARCTIC (Fan et al., CVPR 2023): bimanual manipulation of articulated objects, SMPL-X bodies.

Format followed: ``arctic_data/data/raw_seqs/<subject>/<obj>_<action>_<NN>.smplx.npy`` as
documented in ``zc-alexfan/arctic`` ``docs/data/data_doc.md`` and read by
``src/arctic/preprocess_dataset.py`` (``construct_loader``): a dict saved with ``np.save``
(``np.load(..., allow_pickle=True).item()``) holding ``transl`` [T,3] (metres, world / mocap
frame), ``global_orient`` [T,3], ``body_pose`` [T,63], ``jaw_pose``/``leye_pose``/``reye_pose``
[T,3] and ``left_hand_pose``/``right_hand_pose`` [T,45] full axis-angle hands (the official
SMPL-X layer is built with ``use_pca=False, flat_hand_mean=True``, ``common/body_models.py``:
zero is a flat hand, as in MOB). The ``.mano.npy``, ``.object.npy`` and ``.egocam.dist.npy``
files beside it are not motion of the body and are not read.

Gender: ``meta/misc.json`` ``[<subject>]["gender"]`` when that file lists the subject, else
"neutral" (noted in ``meta['gender']``). Shape: ARCTIC stores no betas (its exact shape is
the personalised ``meta/subject_vtemplates/<sid>.obj``, issue zc-alexfan/arctic#37), so betas
are zeros(10).

Unconfirmed, and how it is handled:

* frame rate: 30 fps is nowhere stated; it is the official viewer's playback rate
  (``common/viewer.py``) and is used as ``native_fps``;
* up axis of the world frame: not documented. The capture is Vicon mocap like GRAB's (same
  lab), whose world is z-up, so z-up is assumed and nothing is rotated. The adapter checks it:
  a sequence whose body (its +y) leans more than :data:`~mob_builder.corpora.common.MAX_TILT_DEGREES`
  from world +z even in its most upright frames fails with a SourceError naming the axis it does point to.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import check_upright, frames_array, require
from mob_builder.corpora.readers import read_json, read_npy
from mob_builder.errors import SourceError
from mob_builder.motion import MotionSequence, from_flat_poses

FPS = 30.0  # inferred (official viewer playback rate); not stored
NUM_BETAS = 10
SUFFIX = ".smplx.npy"


@lru_cache(maxsize=4)
def _misc(path: str, mtime_ns: int) -> dict:
    data = read_json(Path(path))
    if not isinstance(data, dict):
        raise SourceError(path, f"expected a JSON object keyed by subject, got {type(data).__name__}")
    return data


def subject_gender(data_root: Path, subject: str) -> tuple[str, str]:
    """(gender, note) from ``meta/misc.json``; neutral when the file or the subject is absent."""
    misc = Path(data_root) / "meta" / "misc.json"
    if not misc.is_file():
        return "neutral", "neutral: no meta/misc.json"
    entry = _misc(str(misc), misc.stat().st_mtime_ns).get(subject)
    if not isinstance(entry, dict) or "gender" not in entry:
        return "neutral", f"neutral: meta/misc.json has no gender for {subject}"
    return str(entry["gender"]), "from meta/misc.json"


@register_corpus
class ArcticAdapter(CorpusAdapter):
    name = "arctic"
    family = "smplx"
    native_fps = FPS
    up_axis = "z"
    patterns = ("raw_seqs/*/*.smplx.npy",)
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        path = Path(path)

        array = read_npy(path, allow_objects=True)
        if array.dtype != object or array.shape != ():
            raise SourceError(path, "expected a pickled dict saved with np.save (a 0-d object array), got "
                                    f"{array.dtype} {list(array.shape)}")
        data = array.item()
        if not isinstance(data, dict):
            raise SourceError(path, f"expected a dict of SMPL-X parameters, got {type(data).__name__}")
        parts = [("global_orient", 3), ("body_pose", 63), ("left_hand_pose", 45), ("right_hand_pose", 45)]
        arrays = [frames_array(require(data, key, path), path, key, width) for key, width in parts]
        trans = frames_array(require(data, "transl", path), path, "transl", 3)
        lengths = {key: a.shape[0] for (key, _), a in zip(parts, arrays)} | {"transl": trans.shape[0]}
        if len(set(lengths.values())) != 1:
            raise SourceError(path, f"parameters disagree on the frame count: {lengths}")
        subject = path.parent.name
        data_root = path.parents[2] if len(path.parents) > 2 else Path(root)  # arctic_data/data
        gender, gender_note = subject_gender(data_root, subject)
        seq = self.sequence(
            path, root,
            poses=from_flat_poses(np.concatenate(arrays, axis=1), self.family, str(path)),  # 156: jaw, eyes dropped
            trans=trans,
            betas=np.zeros(NUM_BETAS),
            gender=gender,
            meta={"subject": subject, "sequence": path.name[: -len(SUFFIX)], "gender": gender_note,
                  "betas": "zeros: ARCTIC's shape is the personalised meta/subject_vtemplates mesh",
                  "fps": "30 (inferred from the official viewer)", "up_axis": "z (assumed; checked upright)"},
        )
        check_upright(seq, path, self.name, "assumed z, unconfirmed")
        return [seq]
