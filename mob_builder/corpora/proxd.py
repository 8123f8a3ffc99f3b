"""PROX-D (Hassan et al., ICCV 2019): per-frame SMPL-X fits of the PROX qualitative recordings.

Format followed: the released ``PROXD/<rec>/results/<frame>/000.pkl`` fittings and the
per-scene ``cam2world/<Scene>.json`` of the PROX qualitative dataset, as read by the official
viewer ``mohamedhassanmus/prox`` ``prox/viz/viz_fitting.py`` and written by
``prox/fit_single_frame.py`` with ``cfg_files/PROXD.yaml``:

* ``<rec>`` = ``<Scene>_<SubjectID>_<SeqID>`` (``N0Sofa_00145_01``); ``<frame>`` =
  ``s001_frame_%05d__HH.MM.SS.mmm``; one pickle (protocol 2) per frame, a dict of float32
  arrays ``transl`` (1,3), ``global_orient`` (1,3), ``body_pose`` (1,63, VPoser-decoded
  axis-angle), ``betas`` (1,10; ``beta`` in some qualitative files, as HuMoR notes),
  ``left_hand_pose``/``right_hand_pose`` (1,12, **PCA**), jaw/eyes, ``expression``,
  ``pose_embedding``, ``camera_rotation``, ``camera_translation`` (ignored);
* parameters are in the Kinect colour-camera frame (OpenCV: x right, y down, z forward),
  metres; ``cam2world/<Scene>.json`` is a bare 4x4 list, T_world<-camera, into the z-up
  scene-scan frame (the viewer applies ``body.transform(cam2world)`` to camera-frame vertices);
* 30 fps (Kinect; not stored; HuMoR's ``QUAL_FPS = 30``), frame index = ``frame_%05d``.

Gender is not stored: subject ids 162, 3452, 159 and 3403 are female and all others male (the
official viewer's list). Hands are 12 PCA coefficients with ``flat_hand_mean=False``; decoding
them needs the licensed SMPL-X model, so we pose :func:`~.common.relaxed_hand_pose` (the mean
those coefficients are centred on). Betas are fitted per frame; we store their mean.

Missing frames (no ``000.pkl``, or a frame number absent from the sequence) and non-finite fits
occur (HuMoR: "No PROX results exist", "PROX results nan"). They are handled by
:func:`~.common.assemble_frames`: leading/trailing ones are trimmed, interior gaps up to
:data:`MAX_FILL_SECONDS` are slerp-interpolated, a longer gap splits the recording into runs
(every run of at least :data:`~.common.MIN_RUN_SECONDS` is a sequence of its own, id
``...#0@<first slot>``, all in the recording's split), and a recording with fewer than
:data:`MIN_VALID_FRACTION` usable frames fails, naming its folder.

The SMPL root turns about the pelvis, so the camera-to-world change is made about the posing
body's rest pelvis J0 (``transl -> R (transl + J0) - J0 + t``, :func:`~.common.camera_to_world`):
a stored motion lies in its scan's frame, where the released scan can be overlaid.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import assemble_frames, camera_to_world, read_pca_fit
from mob_builder.corpora.readers import read_transform
from mob_builder.errors import SourceError
from mob_builder.motion import MotionSequence

#: Subject ids of the female PROX subjects (official ``viz_fitting.py``); all others are male.
FEMALE_SUBJECTS = frozenset({162, 3452, 159, 3403})
FPS = 30.0

FRAME_NAME = re.compile(r"^s(\d+)_frame_(\d+)__")
#: The fits of one recording folder ``PROXD/<rec>`` (its ``meshes/`` would not change the motion).
MEMBERS = "results/*/000.pkl"


@register_corpus
class ProxdAdapter(CorpusAdapter):
    name = "proxd"
    family = "smplx"
    native_fps = FPS
    up_axis = "camera"
    patterns = (f"PROXD/*/{MEMBERS}",)  # one source per recording: its PROXD/<rec> folder
    member_glob = MEMBERS
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        folder, root = Path(path), Path(root)
        parts = folder.name.split("_")
        if len(parts) < 3 or not parts[1].isdigit():
            raise SourceError(folder, "recording folder name is not <Scene>_<SubjectID>_<SeqID>")
        scene, subject = parts[0], int(parts[1])
        cam2world = read_transform(root / "cam2world" / f"{scene}.json", "cam2world")

        frame_dirs: dict[int, Path] = {}
        for frame_dir in sorted(p for p in (folder / "results").iterdir() if p.is_dir()):
            match = FRAME_NAME.match(frame_dir.name)
            if match is None:
                raise SourceError(frame_dir, "frame folder name is not s<session>_frame_<number>__<time>")
            number = int(match.group(2))
            if number in frame_dirs:
                raise SourceError(frame_dir, f"frame number {number} appears twice")
            frame_dirs[number] = frame_dir
        if not frame_dirs:
            raise SourceError(folder, "no frame folders under results/")
        first = min(frame_dirs)
        slots = max(frame_dirs) - first + 1

        frames, betas, nonfinite = {}, {}, 0
        for number, frame_dir in frame_dirs.items():
            pkl = frame_dir / "000.pkl"
            if not pkl.is_file():
                continue  # a missing fit: handled as a gap
            fit = read_pca_fit(pkl, beta_keys=("betas", "beta"))  # either name is read
            if fit is None:
                nonfinite += 1
                continue  # a NaN/inf fit: handled as a gap
            frames[number - first], betas[number - first] = fit[:2], fit[2]
        runs = assemble_frames(folder, slots, frames, FPS)
        out = []
        for run in runs:  # each gap-free run of the recording is a sequence (same capture: same split)
            shapes = np.stack([betas[k] for k in run.kept])
            seq = self.sequence(
                folder, root, poses=run.poses, trans=run.trans, betas=shapes.mean(axis=0),
                gender="female" if subject in FEMALE_SUBJECTS else "male",
                meta={"scene": scene, "subject": subject, "first_frame": first + run.first,
                      "frames_nonfinite": nonfinite, "hands": "relaxed (PCA coefficients not decoded)",
                      "betas_std_max": float(shapes.std(axis=0).max()), **run.run_meta(len(runs))},
            )
            out.append(camera_to_world(seq, cam2world, self.rest_pelvis(seq)))
        return out
