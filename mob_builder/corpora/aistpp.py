"""AIST++ (Li et al., ICCV 2021 "AI Choreographer"): SMPL fits of multi-view dance videos.

Format followed: the annotation release (``fullset.zip``) as documented by
``google/aistplusplus_api`` ``README.md`` and read by ``aist_plusplus/loader.py``
(``load_motion``); the files are written by ``processing/run_estimate_smpl.py``:

* ``motions/<seq_name>.pkl``: one plain pickle (a dict) per sequence (all nine views share
  it, ``cAll`` in the name) with ``smpl_poses`` [N,72] (the writer; the loader's comment and
  ``demos/run_vis.py`` use [N,24,3]: both are accepted), ``smpl_trans`` [N,3] and
  ``smpl_scaling`` (one number, stored as (1,) or (1,1)), ``smpl_loss`` (a float);
* ``ignore_list.txt`` at the annotation root: sequences the authors advise excluding (poor
  reconstructions); a listed sequence is reported as skipped (SkippedSource), not read.

Conventions undone: the fits pose ``scaling * SMPL(betas=0) + smpl_trans`` (the
``liruilong940607/smplx`` fork's ``SMPL.forward``), so a standard SMPL in metres has
``transl = smpl_trans / smpl_scaling``; the world is y-up (as in EDGE's
``dataset/dance_dataset.py``, third-party) and is turned to z-up. Frame rate: exactly 60 fps
(``google/aistplusplus_dataset`` ``download.html``), not stored in the files.

Body: SMPL, no hands (the two SMPL hand joints are dropped, fingers stay zero). The files store
no betas and no gender: the official fitting keeps betas at zero (learning rate 0) with
``SMPL(gender='MALE')``, so betas are zeros(10) and gender is "male" (not "neutral": that is the
model the released fits were made with).
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import frames_array, number, require, y_up_to_z_up
from mob_builder.corpora.readers import load_pickle
from mob_builder.errors import SkippedSource, SourceError
from mob_builder.motion import MotionSequence, from_flat_poses

FPS = 60.0
NUM_BETAS = 10
IGNORE_LIST = "ignore_list.txt"
_CAMERA = re.compile(r"_c(?:\d\d|All)_")


def _canonical(name: str) -> str:
    """A sequence name with its camera field set to ``cAll`` (video names use c01..c09)."""
    return _CAMERA.sub("_cAll_", name.strip())


@lru_cache(maxsize=8)
def _ignored(list_file: str, mtime_ns: int) -> frozenset[str]:
    text = Path(list_file).read_text(encoding="utf-8", errors="replace")
    names = set()
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            token = Path(line.split()[0]).name
            names.add(_canonical(token.removesuffix(".pkl")))
    return frozenset(names)


def ignored_sequences(corpus_root: Path) -> frozenset[str]:
    """Names listed in ``<root>/ignore_list.txt`` (empty when the file is absent)."""
    list_file = Path(corpus_root) / IGNORE_LIST
    if not list_file.is_file():
        return frozenset()
    return _ignored(str(list_file), list_file.stat().st_mtime_ns)


def _scaling(value: object, path: Path) -> float:
    scale = number(value, path, "smpl_scaling")
    if not np.isfinite(scale) or scale <= 0:
        raise SourceError(path, f"smpl_scaling must be a positive number, got {scale}")
    return scale


@register_corpus
class AistppAdapter(CorpusAdapter):
    name = "aistpp"
    family = "smpl"
    native_fps = FPS
    up_axis = "y"
    patterns = ("motions/*.pkl",)
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        path = Path(path)
        # ignore_list.txt sits at the annotation root, i.e. beside motions/
        for base in dict.fromkeys((Path(root), path.parent.parent)):
            if _canonical(path.stem) in ignored_sequences(base):
                raise SkippedSource(path, f"listed in {IGNORE_LIST} (excluded by the AIST++ authors)")

        data = load_pickle(path, expect=dict)
        poses = frames_array(require(data, "smpl_poses", path), path, "smpl_poses", 72)
        trans = frames_array(require(data, "smpl_trans", path), path, "smpl_trans", 3)
        scale = _scaling(require(data, "smpl_scaling", path), path)
        if poses.shape[0] != trans.shape[0]:
            raise SourceError(path, f"smpl_poses has {poses.shape[0]} frames but smpl_trans has {trans.shape[0]}")
        seq = self.sequence(
            path, root,
            poses=from_flat_poses(poses, self.family, str(path)),
            trans=trans / scale,
            betas=np.zeros(NUM_BETAS),
            gender="male",
            meta={"smpl_scaling": scale, "gender": "male: the SMPL model of the official fits (none stored)",
                  "betas": "zeros: the official fits keep betas at zero"},
        )
        return [y_up_to_z_up(seq, self.rest_pelvis(seq))]
