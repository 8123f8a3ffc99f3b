"""GRAB (Taheri et al., ECCV 2020): whole-body SMPL-X grasps of 51 objects by 10 subjects.

Format followed: the released ``GRAB/grab/<subject>/<object>_<intent>[_<k>].npz`` files (one per
sequence, after ``grab/unzip_grab.py``) as read by GRAB's own code, ``otaheri/GRAB``
``tools/utils.py`` (``parse_npz``: every entry is a pickled 0-d array unwrapped with ``.item()``)
and ``grab/grab_preprocessing.py`` / ``grab/save_grab_vertices.py`` (the keys below):

* ``gender`` ('male' / 'female'), ``sbj_id`` ('s1'), ``obj_name``, ``n_frames``, ``n_comps``
  (24), ``framerate`` (120);
* ``body`` = ``{'params': {...}, 'vtemp': 'tools/subject_meshes/<gender>/<sid>.ply'}`` with
  ``transl`` [T,3] (metres, z-up mocap world), ``global_orient`` [T,3], ``body_pose`` [T,63],
  ``jaw_pose``/``leye_pose``/``reye_pose`` [T,3], ``left_hand_pose``/``right_hand_pose`` [T,24]
  (hand **PCA** coefficients, ``flat_hand_mean=False``), ``expression`` [T,10] and ``fullpose``
  [T,165] (55 joints axis-angle, full hands);
* ``lhand``/``rhand``/``object``/``table``/``contact``: not used here.

Poses come from ``fullpose`` (root, body and the full 45-D hands; jaw and eyes dropped), not
from the 24 PCA coefficients, which need the licensed SMPL-X PCA basis. That ``fullpose``
holds *absolute* hand rotations (smplx's ``full_pose`` adds the hand mean; zero = flat hand,
MOB's convention) is unconfirmed in the sources read; it is assumed. Files without
``fullpose`` fall back to ``global_orient`` + ``body_pose`` and SMPL-X's relaxed mean hands
(:func:`~mob_builder.corpora.common.relaxed_hand_pose`), noted in ``meta['hands']``.

Shape: GRAB poses a personalised vertex template (``body['vtemp']``), not betas. Betas are
read from the per-subject ``tools/subject_meshes/<gender>/<sid>_betas.npy`` (path from
third-party GRAB loaders; it is the vtemp path with ``.ply`` -> ``_betas.npy``); when that file
is absent the betas are zeros(10) and ``meta['betas']`` says so.

Frame rate: stored per file (``framerate``, 120 in the release). No filtering by contact
(the official preprocessing's ``only_contact`` is not applied).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import frames_array, number, relaxed_hand_pose, require
from mob_builder.corpora.readers import read_npy, read_npz
from mob_builder.errors import SourceError
from mob_builder.motion import MotionSequence, from_flat_poses

NUM_BETAS = 10


def _text(value: object) -> str:
    if isinstance(value, np.ndarray):
        value = value.item() if value.shape == () else value.reshape(-1)[0]
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    return str(value)


@register_corpus
class GrabAdapter(CorpusAdapter):
    name = "grab"
    family = "smplx"
    native_fps = None  # stored per file ("framerate", 120 in the release)
    up_axis = "z"
    patterns = ("grab/*/*.npz",)
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        path = Path(path)
        data = read_npz(path, required=("body",), optional=("gender", "sbj_id", "obj_name", "n_frames", "framerate"),
                        allow_objects=True, unwrap=True)  # GRAB's parse_npz; lhand, object, contact... unread
        body = require(data, "body", path)
        if not isinstance(body, dict):
            raise SourceError(path, f"'body' must be a pickled dict, got {type(body).__name__}")
        params = require(body, "params", path, "body")
        if not isinstance(params, dict):
            raise SourceError(path, f"body['params'] must be a dict, got {type(params).__name__}")
        where = "body['params']"
        transl = frames_array(require(params, "transl", path, where), path, f"{where}['transl']", 3)
        t = transl.shape[0]
        meta: dict = {}
        if "fullpose" in params:
            full = frames_array(params["fullpose"], path, f"{where}['fullpose']", 165)
            poses = from_flat_poses(full, "smplx", str(path))
            meta["hands"] = "fullpose (full 45-D hands, assumed absolute / flat hand mean)"
        else:
            orient = frames_array(require(params, "global_orient", path, where), path, f"{where}['global_orient']", 3)
            body_pose = frames_array(require(params, "body_pose", path, where), path, f"{where}['body_pose']", 63)
            poses = from_flat_poses(np.concatenate([orient, body_pose], axis=1), "smplx", str(path))
            poses[:, 22:] = relaxed_hand_pose()[None]
            meta["hands"] = "no fullpose: 24-D PCA hands not decodable without SMPL-X model files; relaxed mean hands"
        if poses.shape[0] != t:
            raise SourceError(path, f"{where}: poses have {poses.shape[0]} frames but transl has {t}")
        if "n_frames" in data and int(number(data["n_frames"], path, "n_frames")) != t:
            raise SourceError(path, f"n_frames is {int(number(data['n_frames'], path, 'n_frames'))} but "
                                    f"{where}['transl'] has {t} frames")
        if "framerate" not in data:
            raise SourceError(path, f"missing frame rate: key 'framerate' absent (keys present: {list(data.members)})")
        fps = number(data["framerate"], path, "framerate")
        if not np.isfinite(fps) or fps <= 0:
            raise SourceError(path, f"framerate must be one positive number, got {fps}")
        gender = _text(require(data, "gender", path))
        subject = _text(data["sbj_id"]) if "sbj_id" in data else path.parent.name
        betas, betas_note = self._betas(path, root, body, gender, subject)
        meta.update({"betas": betas_note, "subject": subject, "source_fps": fps})
        if "obj_name" in data:
            meta["object"] = _text(data["obj_name"])
        seq = self.sequence(path, root, poses=poses, trans=transl, betas=betas, gender=gender, fps=fps, meta=meta)
        return [seq]

    @staticmethod
    def _betas(path: Path, root: Path, body: dict, gender: str, subject: str) -> tuple[np.ndarray, str]:
        """The subject's ``<sid>_betas.npy`` beside its template mesh, or zeros(10)."""
        grab_root = path.parents[2] if len(path.parents) > 2 else Path(root)  # GRAB/ (vtemp paths are relative to it)
        candidates = []
        vtemp = body.get("vtemp")
        if isinstance(vtemp, (str, bytes, np.ndarray)):
            rel = _text(vtemp)
            if rel.endswith(".ply"):
                candidates.append(rel[: -len(".ply")] + "_betas.npy")
        candidates.append(f"tools/subject_meshes/{gender}/{subject}_betas.npy")
        for rel in candidates:
            for base in dict.fromkeys((grab_root, Path(root))):
                file = Path(base) / rel
                if file.is_file():
                    values = read_npy(file)
                    betas = np.asarray(values, dtype=np.float64).reshape(-1)
                    if betas.size == 0 or not np.isfinite(betas).all():
                        raise SourceError(file, f"betas file holds {betas.size} values, some non-finite or none")
                    return betas, f"from {rel}"
        return np.zeros(NUM_BETAS), ("absent (no tools/subject_meshes/<gender>/<sid>_betas.npy): zero betas; "
                                     "GRAB's exact shape is the personalised vtemp mesh")
