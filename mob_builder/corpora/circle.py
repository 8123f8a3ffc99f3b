"""CIRCLE (Araujo et al., CVPR 2023, "CIRCLE: Capture In Rich Contextual Environments"): MoSh
SMPL-X fits of full-body reaching motions captured in VR scenes, one person per sequence.

Format followed: the release ``CIRCLE_movement.zip`` as described by
``Stanford-TML/circle_dataset`` ``README.md`` and read by its renderer
``src/render/blender_render.py`` (paths as reported in issue #6):
``CIRCLE_movement/<subject>/<scene_task>/<n>/<seq>/<seq>.npz`` (exactly one npz per sequence
folder, beside a ``.bvh`` and ``vr_data.json`` that we do not need) with AMASS-style keys:

* ``poses`` ``[N, D]`` axis-angle: the renderer takes ``[:, 0:3]`` root, ``[:, 3:66]`` body and
  ``[:, -90:]`` both hands (full 15 joints each, not PCA). ``D`` is unconfirmed: 165 (SMPL-X
  with jaw and eyes at 66:75) is expected and 156 is accepted; the same slices are used;
* ``trans`` ``[N, 3]`` metres; ``betas`` ``[B]`` (one set; B unconfirmed, MoSh uses 16), absent
  where MoSh++ fitted a personal ``v_template`` (then the sequence has no betas);
* ``gender`` a string scalar (the renderer's model folder name); ``mocap_frame_rate`` the rate,
  read from each file.

The files come from MoSh++'s writer (``MoSh.load_as_amass_npz``), so they also hold members we
never read (``markers_latent_vids``, a pickled dict, and the rest): only the keys above are
decompressed. A MoSh++ stage-I file beside a take (``<gender>_stagei.npz``, no motion) is
reported as skipped, not failed.

Hands are relative to the flat hand (``human_body_prior``'s ``BodyModel`` adds no hand mean;
inferred). **Frame:** the README says "All sequences are stored assuming a Y up, -Z forward
frame of reference" (the VR scene frame, metres); we turn y-up into z-up
(:func:`~mob_builder.corpora.common.y_up_to_z_up`), which maps -Z forward to +Y.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.corpora.amass import no_motion_reason
from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import frames_array, require, y_up_to_z_up
from mob_builder.corpora.readers import read_npz
from mob_builder.errors import SkippedSource, SourceError
from mob_builder.motion import MotionSequence, from_flat_poses

#: The members read (MoSh++'s markers, latent labels, per-part poses... are not).
KEYS = ("poses", "trans", "betas", "mocap_frame_rate", "gender")
#: Pose widths with the layout ``root 3 | body 63 | (jaw, eyes 9) | hands 90``.
POSE_WIDTHS = (156, 165)


def circle_frame_rate(arrays: dict, path: Path) -> float:
    value = frames_array(require(arrays, "mocap_frame_rate", path), path, "mocap_frame_rate").reshape(-1)
    if value.size != 1 or not np.isfinite(value[0]) or value[0] <= 0:
        raise SourceError(path, f"mocap_frame_rate must be one positive number, got {value.tolist()}")
    return float(value[0])


@register_corpus
class CircleAdapter(CorpusAdapter):
    name = "circle"
    family = "smplx"
    native_fps = None  # stored per file (mocap_frame_rate)
    up_axis = "y"  # "Y up, -Z forward" (README)
    # the corpus root holds CIRCLE_movement/ (as unzipped), or is that folder itself
    patterns = ("CIRCLE_movement/*/*/*/*/*.npz", "*/*/*/*/*.npz")
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        arrays = read_npz(path, optional=KEYS)  # the other members MoSh++ writes are never decompressed
        if "poses" not in arrays and "trans" not in arrays:
            raise SkippedSource(path, no_motion_reason(path))
        poses = frames_array(require(arrays, "poses", path), path, "poses")
        if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS:
            raise SourceError(path, f"poses must be [N, 165] (SMPL-X) or [N, 156], got shape {list(poses.shape)}")
        trans = frames_array(require(arrays, "trans", path), path, "trans", 3)
        if trans.shape[0] != poses.shape[0]:
            raise SourceError(path, f"frame counts differ: poses {poses.shape[0]}, trans {trans.shape[0]}")
        if "betas" not in arrays and "v_template" in arrays.members:  # MoSh++ fitted a personal template
            betas = np.zeros(0)
        else:
            betas = frames_array(require(arrays, "betas", path), path, "betas").reshape(-1)
        fps = circle_frame_rate(arrays, path)
        flat = np.concatenate([poses[:, :66], poses[:, -90:]], axis=1)  # the renderer's slices
        y_up = self.sequence(
            path, root,
            poses=from_flat_poses(flat, self.family, str(path)),
            trans=trans,
            betas=betas,
            gender=require(arrays, "gender", path),
            fps=fps,
            meta={"source_fps": fps, "pose_width": int(poses.shape[1])},
        )
        return [y_up_to_z_up(y_up, self.rest_pelvis(y_up))]
