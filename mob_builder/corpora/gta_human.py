"""GTA-Human (Cai et al., "Playing for 3D Human Recovery", TPAMI 2024): SMPL / SMPL-X fits of
synthetic GTA-V video, in the camera frame.

Format followed: the release documented in ``caizhongang/gta-human_toolbox`` (``README.md``,
``gta-human/README.md``, ``gta-human_v2/README.md``) and read by its visualizers
(``gta-human/visualizer.py``, ``gta-human_v2/visualizer_3d.py``) and by ``open-mmlab/mmhuman3d``
(``mmhuman3d/data/data_converters/gta_human.py``, ``gta_human2.py``).

**v1 (main format)**, ``annotations/seq_XXXXXXXX.pkl``: one plain pickled ``dict`` per sequence
(one person), read like mmhuman3d (``pickle.load(f, encoding='latin1')``) with
``global_orient`` [n,3], ``body_pose`` [n,69] (23 SMPL joints, axis-angle), ``betas`` [n,10]
(per frame), ``transl`` [n,3], plus ``is_male``, ``fov``, keypoints, ``num_frames``... The
official visualizer poses them with the *neutral* SMPL (``smpl/SMPL_NEUTRAL.npz``) although
``is_male`` exists, so the sequences are neutral (``is_male`` is kept in ``meta``).

**v2 (GTA-Human II)**, ``annotations/seq_XXXXXXXX/<pid>.npz``: one npz per person, scalars as
0-d arrays, SMPL-X neutral with ``body_pose`` [n,63] (the README's (n,69) contradicts both
official loaders, which feed it to SMPL-X / reshape it to 21 joints: 69 is rejected),
``left_hand_pose``/``right_hand_pose`` [n,24] **PCA coefficients** and ``is_valid_smplx``.
Persons with ``is_valid_smplx`` false carry no SMPL-X parameters and are skipped. The persons of
one sequence share a camera, so ``meta["capture"]`` is the sequence name. mmhuman3d's internal
flat layout ``annotations_{single,multiple}_person/seq_XXXXXXXX_PPPPPP.npz`` is read too.
The PCA hands cannot be decoded without the licensed SMPL-X basis. The official loader
(``gta-human_v2/visualizer_3d.py``) builds SMPL-X with ``flat_hand_mean=True``, so zero
coefficients are a flat hand, and that is how v2 hands are posed (not SMPL-X's relaxed mean,
which is the zero of ``flat_hand_mean=False`` fits such as PROX-D's and EgoBody's). Jaw, eyes and
expression are not stored.

Betas are stored per frame; we keep their mean over the sequence (``meta["betas_spread"]`` is
the largest per-coefficient standard deviation).

**Frame.** Parameters are in the OpenCV camera frame (x right, y down, z forward; the
visualizers render "in camera coord"), metres. No camera extrinsics are released, so there is
no world frame: we turn the camera frame into a y-up frame with the 180-degree flip about x
(:data:`~mob_builder.corpora.common.OPENCV_TO_Y_UP`) and that into z-up. Gravity is then only
*approximately* -z: the GTA camera may be tilted (pitch/roll), which the data cannot undo; the
camera sits at the origin, and the floor is re-set per sequence downstream anyway.

**Frame rate (unconfirmed).** Not stored and not stated; every official visualizer writes its
video at 15 fps, so :attr:`GtaHumanAdapter.native_fps` = 15 (change it on a subclass if the
authors say otherwise).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import (
    OPENCV_TO_Y_UP,
    frames_array,
    mean_betas,
    require,
    y_up_to_z_up,
)
from mob_builder.corpora.readers import load_pickle, read_npz
from mob_builder.errors import SkippedSource, SourceError
from mob_builder.motion import MotionSequence, from_flat_poses


def _scalar(value: object) -> object:
    array = np.asarray(value)
    return array.item() if array.shape == () else value


def _capture_and_person(path: Path) -> tuple[str, str]:
    """(sequence name, person id) of a v2 file: ``seq_X/<pid>.npz`` or mmhuman3d's ``seq_X_<pid>.npz``."""
    stem = path.stem
    if stem.startswith("seq_") and len(stem) >= 19 and stem[12] == "_":
        return stem[:12], stem[13:19]
    return path.parent.name, stem


@register_corpus
class GtaHumanAdapter(CorpusAdapter):
    name = "gta_human"
    family = "smpl"  # v1; v2 (GTA-Human II) sequences are "smplx"
    native_fps = 15.0  # unconfirmed: not stored; the official visualizers write 15 fps video
    up_axis = "camera"  # OpenCV camera frame, no extrinsics released
    patterns = (
        "annotations/seq_*.pkl",  # v1
        "annotations/seq_*/*.npz",  # v2 (release tree)
        "annotations_single_person/seq_*.npz",  # v2 (mmhuman3d's converter layout)
        "annotations_multiple_person/seq_*.npz",
    )
    mirror = True

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        path = Path(path)
        if path.suffix == ".npz":
            return [self._read_v2(path, root)]
        return [self._read_v1(path, root)]

    def _params(self, data: dict, path: Path, body_width: int) -> tuple[np.ndarray, ...]:
        orient = frames_array(require(data, "global_orient", path), path, "global_orient", 3)
        body = require(data, "body_pose", path)
        width = int(np.prod(np.shape(body)[1:])) if np.ndim(body) >= 2 else -1
        if body_width == 63 and width == 69:
            raise SourceError(path, "body_pose has 69 values per frame (SMPL's 23 joints) but GTA-Human II is "
                                    "SMPL-X (63 = 21 joints): not the format the official loaders read")
        body = frames_array(body, path, "body_pose", body_width)
        transl = frames_array(require(data, "transl", path), path, "transl", 3)
        betas = frames_array(require(data, "betas", path), path, "betas")
        count = orient.shape[0]
        if body.shape[0] != count or transl.shape[0] != count:
            raise SourceError(path, f"frame counts differ: global_orient {count}, body_pose {body.shape[0]}, "
                                    f"transl {transl.shape[0]}")
        betas, spread = mean_betas(betas, count, path)
        return orient, body, transl, betas, spread

    def _sequence(self, path: Path, root: Path, flat: np.ndarray, family: str, transl: np.ndarray,
                  betas: np.ndarray, meta: dict) -> MotionSequence:
        fps = float(self.native_fps)
        camera = self.sequence(
            path, root,
            poses=from_flat_poses(flat, family, str(path)),
            trans=transl,
            betas=betas,
            gender="neutral",  # the official loaders pose the neutral model (is_male kept in meta)
            family=family,
            meta={"source_fps": fps, "fps_assumed": True, "frame": "opencv camera (gravity only approximately -z)",
                  **meta},
        )
        pelvis = self.rest_pelvis(camera)
        return y_up_to_z_up(camera.rotate_world(OPENCV_TO_Y_UP, pelvis=pelvis), pelvis)

    def _read_v1(self, path: Path, root: Path) -> MotionSequence:
        data = load_pickle(path, expect=dict)
        orient, body, transl, betas, spread = self._params(data, path, 69)
        flat = np.concatenate([orient, body], axis=1)  # [n, 72] SMPL
        meta = {"release": "v1", "betas_spread": spread, "is_male": bool(_scalar(data.get("is_male", False)))}
        if "num_frames" in data and int(_scalar(data["num_frames"])) != flat.shape[0]:
            meta["num_frames_stored"] = int(_scalar(data["num_frames"]))
        return self._sequence(path, root, flat, "smpl", transl, betas, meta)

    def _read_v2(self, path: Path, root: Path) -> MotionSequence:
        data = read_npz(path, required=("is_valid_smplx",),
                        optional=("global_orient", "body_pose", "transl", "betas", "is_male"))
        capture, person = _capture_and_person(path)
        valid = _scalar(require(data, "is_valid_smplx", path))
        if not bool(valid):
            raise SkippedSource(path, "is_valid_smplx is false: no SMPL-X parameters for this person")
        orient, body, transl, betas, spread = self._params(data, path, 63)
        # the official loader's SMPL-X has flat_hand_mean=True: zero PCA coefficients are a flat hand,
        # which is what we pose (the coefficients themselves need the licensed basis)
        hands = np.zeros((orient.shape[0], 90))
        flat = np.concatenate([orient, body, hands], axis=1)  # [n, 156]: root, body, both hands
        meta = {"release": "v2", "capture": capture, "person_id": person, "betas_spread": spread,
                "hands": "flat (flat_hand_mean=True as the official loader; PCA coefficients not decoded)",
                "is_male": bool(_scalar(data.get("is_male", False)))}
        return self._sequence(path, root, flat, "smplx", transl, betas, meta)
