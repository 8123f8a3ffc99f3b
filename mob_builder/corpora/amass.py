"""AMASS (Mahmood et al., ICCV 2019): SMPL-H (or SMPL-X) fits of many mocap archives.

Format followed: the released per-sequence ``*_poses.npz`` (SMPL+H G) and ``*_stageii.npz``
(SMPL-X N) files as read by AMASS's own loader (``nghorbani/amass``,
``src/amass/data/prepare_data.py``) and ``human_body_prior``'s ``BodyModel``:

* ``poses`` ``[T, 156]`` (SMPL-H: root 3, body 63, hands 90) or ``[T, 165]`` (SMPL-X: root,
  body, jaw, eyes, hands), axis-angle, flat hand mean;
* ``trans`` ``[T, 3]`` metres, z up; ``betas`` ``[16]`` (SMPL-H) or ``[B]``;
* ``gender`` a 0-d array of str **or bytes** (``b'female'``);
* ``mocap_framerate`` (SMPL-H release) or ``mocap_frame_rate`` (SMPL-X release), float.

Only the members above are read (:func:`~.readers.read_npz` never decompresses the others), so
the SMPL-X N files as MoSh++ writes them (``MoSh.load_as_amass_npz``: ``np.savez`` of its dict,
with ``markers_latent_vids`` a pickled dict, ``latent_labels``, ``markers_latent``,
``mocap_time_length``, ``num_betas``, ``root_orient``/``pose_body``/``pose_hand``/``pose_jaw``/
``pose_eye``) read like the SMPL+H G ones.

Files without motion (neither ``poses`` nor ``trans``) are reported as skipped, not failed: the
SMPL+H release's ``shape.npz`` (``betas``, ``gender``) and MoSh++'s ``<gender>_stagei.npz``
beside the SMPL-X takes (gender, surface model, marker layout, ``betas`` or ``v_template``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.readers import read_npz
from mob_builder.errors import SkippedSource, SourceError
from mob_builder.motion import MotionSequence, from_flat_poses

RATE_KEYS = ("mocap_framerate", "mocap_frame_rate")
#: The members read; the rest (SMPL-X releases add markers, latent vids as object arrays...) are not.
KEYS = ("poses", "trans", "betas", "gender", "surface_model_type", *RATE_KEYS)


def no_motion_reason(path: Path) -> str:
    """Why an npz holding neither ``poses`` nor ``trans`` is skipped, not failed."""
    if Path(path).name.endswith("_stagei.npz"):
        return "MoSh++ stage-I file (body shape and marker layout of the subject, no motion)"
    return "body-shape file (no poses or trans: no motion)"


def amass_frame_rate(arrays: dict[str, np.ndarray], path: Path) -> float:
    for key in RATE_KEYS:
        if key in arrays:
            value = np.asarray(arrays[key], dtype=np.float64).reshape(-1)
            if value.size != 1:
                raise SourceError(path, f"{key} must be one number, got shape {list(arrays[key].shape)}")
            return float(value[0])
    raise SourceError(path, f"missing frame rate: neither {RATE_KEYS[0]!r} nor {RATE_KEYS[1]!r} is present")


@register_corpus
class AmassAdapter(CorpusAdapter):
    name = "amass"
    family = "smplh"
    native_fps = None  # stored per file
    up_axis = "z"
    patterns = ("**/*.npz",)
    mirror = False  # the paper mirrors every corpus except AMASS

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        arrays = read_npz(path, optional=KEYS)
        if "poses" not in arrays and "trans" not in arrays:
            raise SkippedSource(path, no_motion_reason(path))
        if "trans" not in arrays:
            raise SourceError(path, f"missing key 'trans' (keys present: {list(arrays.members)})")
        poses = np.asarray(arrays["poses"])
        width = poses.shape[1] if poses.ndim == 2 else None
        family = "smplx" if width == 165 else "smplh"
        surface = arrays.get("surface_model_type")
        if surface is not None and str(surface.item() if surface.shape == () else surface).startswith("smplx"):
            family = "smplx"
        seq = self.sequence(
            path, root,
            poses=from_flat_poses(poses, family, str(path)),
            trans=arrays["trans"],
            betas=arrays.get("betas", np.zeros(0)),
            gender=arrays.get("gender"),
            fps=amass_frame_rate(arrays, path),
            family=family,
            meta={"source_fps": amass_frame_rate(arrays, path)},
        )
        return [seq]
