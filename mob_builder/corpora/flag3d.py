"""FLAG3D (Tang et al., CVPR 2023): SMPL fits of 60 fitness activities, one performer per take.

Format followed: the per-sequence SMPL parameter files ``subset_smpl_param/<SEQ>.pkl`` as read
by the only public loader, ``open-mmlab/mmhuman3d``
``mmhuman3d/data/data_converters/flag3d.py`` (``joblib.load``; "pickle is saved by joblib"),
with the keys and shapes printed in the issue ``AndyTang15/FLAG3D#1``:

* ``poses`` ``[T, 72]`` axis-angle, 24 SMPL joints (``[:, :3]`` the root slot);
* ``shapes`` ``[1, 10]`` betas, one set per sequence; no gender key (neutral SMPL);
* ``Rh`` ``[T, 3]`` axis-angle global rotation; ``Th`` ``[T, 3]`` global translation.

``<SEQ>`` is ``M###P###A###R###`` (group, performer, activity, repetition).

**Convention (inferred from the key names, unconfirmed on real data).** ``poses/shapes/Rh/Th``
are the key names of ``zju3dv/EasyMocap`` (``easymocap/smplmodel/body_model.py``), whose body
model computes ``verts = R(Rh) @ lbs(poses, shapes) + Th``: the root slot turns the body about
the rest pelvis ``j0``, then ``Rh`` turns the result about the *origin*. In standard SMPL terms
(``global_orient`` turning about ``j0``, ``transl`` added after):

* ``R_global = R(Rh) @ R(poses[:, :3])``;
* ``transl = Th + R(Rh) @ j0 - j0``.

The second term changes with ``Rh`` from frame to frame, so it is not a constant the floor could
absorb (mmhuman3d's shortcut ``transl = Th`` is off by up to ~0.3 m). ``j0`` is the pelvis of the
body at the file's betas: the adapter takes the posing body's own J0(betas)
(:meth:`~.base.CorpusAdapter.rest_pelvis`; exact when FLAG3D is posed with SMPL from
``--model-dir``), through the same frame change every adapter uses
(:meth:`~mob_builder.motion.MotionSequence.rotate_world` with a per-frame rotation).

**World frame (unconfirmed).** mmhuman3d treats ``Rh/Th`` as the mocap world (it projects them
with each camera's extrinsics) and FLAG3D's 3D keypoints are z-up metres, so we take the
parameters as z-up metres and leave them in place. No source states the axis, so a sequence
whose body is not upright in that frame fails (:func:`~.common.check_upright`, naming where its
up axis points).

**Frame rate (unconfirmed).** Not stored; mmhuman3d's converter says ``fps=30`` for the video
whose frame count equals ``T``: :attr:`Flag3dAdapter.native_fps` = 30.

**File format.** joblib's format is a pickle stream in which every numpy array is replaced by a
``joblib.numpy_pickle.NumpyArrayWrapper`` followed by the raw array bytes (joblib 0.10+;
``joblib/numpy_pickle.py``), optionally inside a zlib/gzip/bz2/xz/lzma stream. joblib is not a
dependency of MOB, so :func:`~.readers.load_joblib` reads that format (and plain pickles) with the
standard library only, unpickling nothing but numpy arrays, dtypes and builtin containers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import check_upright, frames_array, mean_betas, require
from mob_builder.corpora.readers import load_joblib
from mob_builder.errors import SkippedSource, SourceError
from mob_builder.motion import MotionSequence, from_flat_poses
from mob_builder.rotations import axis_angle_to_matrix


@register_corpus
class Flag3dAdapter(CorpusAdapter):
    name = "flag3d"
    family = "smpl"
    native_fps = 30.0  # unconfirmed: not stored; mmhuman3d's converter uses 30
    up_axis = "z"  # unconfirmed: mocap world, taken as z-up like FLAG3D's 3D keypoints
    patterns = ("subset_smpl_param/*.pkl",)
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        data = load_joblib(path)
        if not isinstance(data, dict):
            raise SourceError(path, f"expected a dict of SMPL parameters, got {type(data).__name__}")
        raw_poses = require(data, "poses", path)
        if np.size(raw_poses) == 0:
            raise SkippedSource(path, "no frames (poses is empty)")
        poses = frames_array(raw_poses, path, "poses", 72)
        rh = frames_array(require(data, "Rh", path), path, "Rh", 3)
        th = frames_array(require(data, "Th", path), path, "Th", 3)
        shapes = frames_array(require(data, "shapes", path), path, "shapes")
        if not (poses.shape[0] == rh.shape[0] == th.shape[0]):
            raise SourceError(path, f"frame counts differ: poses {poses.shape[0]}, Rh {rh.shape[0]}, Th {th.shape[0]}")
        betas, _ = mean_betas(shapes, poses.shape[0], path)  # released as [1, 10]
        fps = float(self.native_fps)
        # EasyMocap's body: the root slot turns lbs(poses, shapes) about its pelvis J0(betas), with
        # no translation; then Rh/Th move that body as a whole, per frame (p -> R(Rh) p + Th)
        body = self.sequence(
            path, root,
            poses=from_flat_poses(poses, self.family, str(path)),
            trans=np.zeros_like(th),
            betas=betas,
            gender="neutral",  # not stored; mmhuman3d poses FLAG3D with the neutral SMPL
            meta={"source_fps": fps, "fps_assumed": True, "convention": "easymocap Rh/Th (inferred)",
                  "root_slot_max_angle": float(np.linalg.norm(poses[:, :3], axis=1).max())},
        )
        seq = self.change_frame(body, axis_angle_to_matrix(rh), th)
        seq.meta["upright_z"] = check_upright(seq, path, self.name, "assumed z (mocap world, unconfirmed)")
        return [seq]
