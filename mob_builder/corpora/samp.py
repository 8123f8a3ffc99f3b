"""SAMP (Hassan et al., ICCV 2021): MoSh++ SMPL-X fits of sitting, lying and walking motion.

**No official loader exists.** ``mohamedhassanmus/SAMP`` ``README.md`` says only "Coming Soon"
and ``Assets/README.md`` (the Unity runtime) points to the downloads without documenting the
pickles; ``mohamedhassanmus/SAMP_Training`` reads exported MotionNet data, not these files.
Format followed: the MoSh stage-II pickles ``pkl/<name>_stageII.pkl`` (e.g.
``chair_mo001_stageII.pkl``) as several third-party loaders agree on them (a SAMP viewer, an
InterScene/UniHSI retargeter, ProtoMotions ``data/scripts/convert_amass_to_proto.py``):

* a (Python 2, latin1) pickle dict, one subject per file;
* ``pose_est_fullposes`` ``[T, 165]`` SMPL-X axis-angle (root, 21 body, jaw, 2 eyes, 15 + 15
  fingers), full hands (no PCA, flat hand mean: the loaders build ``use_pca=False,
  flat_hand_mean=True``); jaw and eyes are dropped (ProtoMotions, too, keeps ``[:66]`` and
  ``[75:]``, the standard SMPL-X ``full_pose`` order);
* ``pose_est_trans`` ``[T, 3]`` metres in the MoSh/Vicon world, **z up** (treated like AMASS);
* ``shape_est_betas`` 1-D (MoSh++ optimises more coefficients than it reports): read as MoSh++'s
  own legacy reader (``nghorbani/moshpp`` ``mosh_head.py``, ``load_as_amass_npz_legacy``) takes
  them, ``shape_est_betas[:ps['num_betas']]`` (16 when ``ps`` does not say), and none when the
  fit used a personal template (``vtemplate_fname``); ``mocap_framerate`` (120 per the loaders).

**Unconfirmed:** gender. The legacy MoSh format stores ``ps['gender']``; where that (or a
top-level ``gender``) is present we use it, otherwise the file stores none and the sequence is
``neutral`` (the third-party loaders hard-code ``'male'``; we do not guess). Also unconfirmed:
the exact length of ``shape_est_betas``, dtypes, and whether ``pkl/`` is the archive's folder
(any ``*_stageII.pkl`` below the corpus root is read). Long static approach segments are kept.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import frames_array, number, require
from mob_builder.corpora.readers import load_pickle
from mob_builder.errors import SkippedSource, SourceError
from mob_builder.motion import MotionSequence, from_flat_poses


def samp_gender(data: dict) -> tuple[object, str]:
    """(gender value, where it came from): ``ps['gender']``, a top-level ``gender``, or None."""
    ps = data.get("ps")
    if isinstance(ps, dict) and ps.get("gender") is not None:
        return ps["gender"], "ps.gender"
    if data.get("gender") is not None:
        return data["gender"], "gender"
    return None, "not stored"


#: MoSh++'s default number of body-shape coefficients where ``ps`` does not say (its legacy reader).
DEFAULT_NUM_BETAS = 16


def samp_betas(data: dict, path: Path) -> tuple[np.ndarray, str]:
    """The betas as MoSh++'s own legacy reader (``MoSh.load_as_amass_npz_legacy``) takes them:
    ``shape_est_betas[:ps['num_betas']]`` (:data:`DEFAULT_NUM_BETAS` when not stored), and none
    when the fit used a personal template mesh (``vtemplate_fname``: its shape is in the template)."""
    if data.get("vtemplate_fname") is not None:
        return np.zeros(0), "none: fitted to a personal template (vtemplate_fname)"
    ps = data.get("ps") if isinstance(data.get("ps"), dict) else {}
    count = ps.get("num_betas")
    count = DEFAULT_NUM_BETAS if count is None else int(number(count, path, "ps.num_betas"))
    if count < 0:
        raise SourceError(path, f"ps.num_betas must not be negative, got {count}")
    betas = frames_array(require(data, "shape_est_betas", path), path, "shape_est_betas").reshape(-1)
    return betas[:count], f"shape_est_betas[:{count}] ({'ps.num_betas' if 'num_betas' in ps else 'default'})"


@register_corpus
class SampAdapter(CorpusAdapter):
    name = "samp"
    family = "smplx"
    native_fps = None  # stored per file (mocap_framerate)
    up_axis = "z"
    patterns = ("**/*_stageII.pkl", "**/*_stageii.pkl")
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        path = Path(path)
        data = load_pickle(path, expect=dict)  # a MoSh stage-II dict
        poses = frames_array(require(data, "pose_est_fullposes", path), path, "pose_est_fullposes", 165)
        trans = frames_array(require(data, "pose_est_trans", path), path, "pose_est_trans", 3)
        betas, betas_source = samp_betas(data, path)
        rate = np.asarray(require(data, "mocap_framerate", path), dtype=np.float64).reshape(-1)
        if rate.size != 1 or not np.isfinite(rate[0]) or rate[0] <= 0:
            raise SourceError(path, f"mocap_framerate must be one positive number, got {data['mocap_framerate']!r}")
        if poses.shape[0] == 0:
            raise SkippedSource(path, "no frames (pose_est_fullposes is empty)")
        if trans.shape[0] != poses.shape[0]:
            raise SourceError(path, f"pose_est_trans has {trans.shape[0]} frames but pose_est_fullposes has "
                                    f"{poses.shape[0]}")
        gender, gender_source = samp_gender(data)
        return [self.sequence(
            path, root, poses=from_flat_poses(poses, self.family, str(path)), trans=trans, betas=betas,
            gender=gender, fps=float(rate[0]),
            meta={"source_fps": float(rate[0]), "gender_source": gender_source, "betas_source": betas_source},
        )]
