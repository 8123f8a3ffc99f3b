"""BEHAVE (Bhatnagar et al., CVPR 2022): SMPL-H fits of one person interacting with an object.

Formats followed (official repository ``xiexh20/behave-dataset``: ``README.md`` for the tree,
the SMPL-H statement and the 30 fps release; ``tools/smpl_params2mesh.py`` and
``data/frame_data.py`` for the per-frame pickles; ``data/seq_utils.py`` for ``info.json``):

* **30 fps release (main)**, ``behave-30fps-params-v1/<seq>/smpl_fit_all.npz`` (also accepted one
  level deeper, ``.../sequences/<seq>/``): ``poses`` ``[T, 156]`` SMPL-H axis-angle (root 3,
  body 63, hands 90; full hands, no hand mean), ``betas`` ``[T, 10]`` (averaged),
  ``trans`` ``[T, 3]`` metres, ``frame_times`` ``[T]`` strings like ``'t0003.033'`` (seconds).
  The npz keys come from third-party loaders (several agree); the rate is not stored (30 fps by
  the release's name and README). ``object_fit_all.npz`` beside it is not a body and is not read.
* **Per-frame release** (keyframes at about 1 fps), ``sequences/<seq>/t<SSSS.mmm>/person/fit02/
  person_fit.pkl``: a pickle dict ``pose`` (156,), ``betas`` (10,), ``trans`` (3,). Read only
  for sequences the 30 fps release does not hold (the two releases' poses differ, issues #31/#38,
  so one sequence is never taken twice); its rate is the median step of the frame-folder times.
* ``info.json`` (beside the npz, or in ``sequences/<seq>/``) holds ``gender`` (male/female).

Frame: the world is the colour camera of Kinect k1, OpenCV (x right, y down, z forward), metres
(issue #32, ``data/kinect_transform.py``). We rotate 180 degrees about x to y-up (issue #32),
then y-up -> z-up. The floor is slightly tilted in that frame (issue #37); not corrected here.
**Unconfirmed:** that the 30 fps npz uses the same camera frame as the pickles (the maintainer
says it comes from "additional data processing"); third-party loaders flip it the same way. As a
guard a sequence whose body is not upright after the flip (leaning more than
:data:`~.common.MAX_TILT_DEGREES` even in its most upright frames, the threshold every adapter shares) fails with a
message naming this convention. The flip turns the body about the posing body's rest pelvis
(exact, ``R (trans + J0) - J0``): a stored motion lies in the k1 camera's frame, turned z-up.

Time gaps (frames dropped for bad registration leave jumps in ``frame_times`` / folder times)
are handled as in :func:`.common.assemble_frames`: short gaps interpolated, a long gap splits the
sequence into runs (each run of at least :data:`~.common.MIN_RUN_SECONDS` a sequence of its own),
too many missing frames -> SourceError. Hand poses are stored but are near
the mean hand (the glove failed, issues #33/#35). ``k*.mocap.json`` (FrankMocap) is not read.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, register_corpus
from mob_builder.corpora.common import (
    OPENCV_TO_Y_UP,
    assemble_frames,
    check_upright,
    frames_array,
    param_vector,
    require,
    y_up_to_z_up,
)
from mob_builder.corpora.readers import load_pickle, read_json, read_npz
from mob_builder.errors import SkippedSource, SourceError
from mob_builder.motion import MotionSequence, from_flat_poses

FPS = 30.0
NPZ_NAME = "smpl_fit_all.npz"
#: The fits of one per-frame ``sequences/<seq>`` folder (it also holds the RGB-D images).
MEMBERS = "t*/person/fit02/person_fit.pkl"
PER_FRAME = f"sequences/*/{MEMBERS}"
FRAME_DIR = re.compile(r"^t(\d+\.\d+)$")
#: A frame time further than this fraction of a step from the regular grid is an error.
GRID_TOLERANCE = 0.3


def parse_times(values: object, path: Path, key: str) -> np.ndarray:
    """Seconds from BEHAVE frame names (``'t0003.033'``, str or bytes) or plain numbers."""
    out = []
    for value in np.asarray(values).reshape(-1).tolist():
        if isinstance(value, bytes):
            value = value.decode("utf-8", errors="replace")
        text = str(value).strip()
        try:
            out.append(float(text[1:] if text[:1] == "t" else text))
        except ValueError:
            raise SourceError(path, f"{key} holds {value!r}, not a time like 't0003.033'") from None
    return np.asarray(out, dtype=np.float64)


def grid_slots(times: np.ndarray, step: float, path: Path, key: str) -> np.ndarray:
    """Integer frame slots of ``times`` on a grid of ``step`` seconds, or a SourceError."""
    if np.any(np.diff(times) <= 0):
        raise SourceError(path, f"{key} is not strictly increasing")
    slots = np.rint((times - times[0]) / step).astype(np.int64)
    off = np.abs(times - times[0] - slots * step).max(initial=0.0)
    if off > GRID_TOLERANCE * step or len(np.unique(slots)) != len(slots):
        raise SourceError(path, f"{key} is not on a regular {step:.4f} s grid (a time is {off:.4f} s off)")
    return slots


@register_corpus
class BehaveAdapter(CorpusAdapter):
    name = "behave"
    family = "smplh"
    native_fps = FPS  # the 30 fps release; per-frame keyframes: from their folder times
    up_axis = "camera"
    patterns = (f"**/{NPZ_NAME}", PER_FRAME)
    member_glob = MEMBERS
    folder_extras = ("info.json",)  # the gender
    mirror = True

    def discover(self, root: Path) -> list[Path]:
        """30 fps npz files, plus ``sequences/<seq>`` folders of sequences no npz holds."""
        found = super().discover(root)
        covered = {p.parent.name for p in found if p.name == NPZ_NAME}
        return [p for p in found if p.name == NPZ_NAME or p.name not in covered]

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        path, root = Path(path), Path(root)
        if path.is_dir():
            runs = self._read_frames(path)
            seq_dir = path
        else:
            runs = self._read_npz(path)
            seq_dir = path.parent
        gender, info_path = self._gender(seq_dir, root, path)
        out = []
        for poses, trans, betas, fps, meta in runs:  # one sequence per gap-free run
            seq = self.sequence(
                path, root, poses=poses, trans=trans, betas=betas, gender=gender, fps=fps,
                meta={"sequence": seq_dir.name, "info_json": self.relative(info_path, root), **meta},
            )
            pelvis = self.rest_pelvis(seq)  # k1 camera (OpenCV) -> y-up -> z-up, about the posing body's pelvis
            seq = y_up_to_z_up(seq.rotate_world(OPENCV_TO_Y_UP, pelvis=pelvis), pelvis)
            seq.meta["upright_z"] = check_upright(seq, path, self.name, "inferred: the k1 colour camera, OpenCV "
                                                                          "y down, flipped to y-up")
            out.append(seq)
        return out

    def _read_npz(self, path: Path):
        arrays = read_npz(path, required=("poses", "trans", "betas"), optional=("frame_times",),
                          allow_objects=True)  # frame_times may be an object array
        poses = frames_array(require(arrays, "poses", path), path, "poses", 156)
        trans = frames_array(require(arrays, "trans", path), path, "trans", 3)
        betas = frames_array(require(arrays, "betas", path), path, "betas")
        count = poses.shape[0]
        if count == 0:
            raise SkippedSource(path, "no frames (poses is empty)")
        if trans.shape[0] != count:
            raise SourceError(path, f"trans has {trans.shape[0]} frames but poses has {count}")
        if betas.ndim == 2 and betas.shape[0] == count:
            shape = betas.mean(axis=0)
        elif betas.ndim == 1:
            shape = betas
        else:
            raise SourceError(path, f"betas must be [T, B] or [B], got shape {list(betas.shape)}")
        if "frame_times" in arrays:
            times = parse_times(arrays["frame_times"], path, "frame_times")
            if times.shape[0] != count:
                raise SourceError(path, f"frame_times has {times.shape[0]} entries but poses has {count} frames")
            step = float(np.median(np.diff(times))) if count > 1 else 1.0 / FPS
            if abs(step * FPS - 1.0) > 0.1:
                raise SourceError(path, f"frame_times advance by a median {step:.3f} s per frame: not the 30 fps "
                                        "release (1/30 s)")
            slots = grid_slots(times, 1.0 / FPS, path, "frame_times")
        else:
            times, slots = None, np.arange(count)
        flat = from_flat_poses(poses, self.family, str(path))
        frames = {int(s): (flat[i], trans[i]) for i, s in enumerate(slots)}
        runs = assemble_frames(path, int(slots[-1]) + 1, frames, FPS)
        out = []
        for run in runs:
            meta = {"release": "30fps", "source_fps": FPS, **run.run_meta(len(runs))}
            if times is not None:
                meta["first_time"] = float(times[0] + run.first / FPS)
            out.append((run.poses, run.trans, shape, FPS, meta))
        return out

    def _read_frames(self, folder: Path):
        entries = []
        for frame_dir in folder.iterdir():
            match = FRAME_DIR.match(frame_dir.name)
            if match and frame_dir.is_dir():
                entries.append((float(match.group(1)), frame_dir))
        entries.sort()
        if len(entries) < 2:
            raise SourceError(folder, f"needs at least 2 frame folders t<seconds>, found {len(entries)}")
        times = np.array([t for t, _ in entries])
        step = float(np.median(np.diff(times)))
        slots = grid_slots(times, step, folder, "frame folder times")
        fps = 1.0 / step
        frames, shapes = {}, {}
        for slot, (_, frame_dir) in zip(slots.tolist(), entries):
            pkl = frame_dir / "person" / "fit02" / "person_fit.pkl"
            if not pkl.is_file():
                continue  # a frame without a fit: a gap
            params = load_pickle(pkl)
            if not isinstance(params, dict):
                raise SourceError(pkl, f"expected a dict with pose, betas, trans, got {type(params).__name__}")
            pose = param_vector(params, "pose", 156, pkl)
            trans = param_vector(params, "trans", 3, pkl)
            frames[slot] = (from_flat_poses(pose[None], self.family, str(pkl))[0], trans)
            shapes[slot] = frames_array(require(params, "betas", pkl), pkl, "betas").reshape(-1)
        runs = assemble_frames(folder, int(slots[-1]) + 1, frames, fps)
        return [(run.poses, run.trans, np.stack([shapes[k] for k in run.kept]).mean(axis=0), fps,
                 {"release": "per-frame fit02", "source_fps": fps, "first_time": float(times[0] + run.first * step),
                  **run.run_meta(len(runs))}) for run in runs]

    @staticmethod
    def _gender(seq_dir: Path, root: Path, source: Path) -> tuple[object, Path]:
        candidates = [seq_dir / "info.json", root / "sequences" / seq_dir.name / "info.json"]
        info_path = next((p for p in candidates if p.is_file()), None)
        if info_path is None:
            raise SourceError(source, f"no info.json for sequence {seq_dir.name} (gender); looked in "
                                      f"{', '.join(str(p) for p in candidates)}")

        info = read_json(info_path)
        if not isinstance(info, dict):
            raise SourceError(info_path, "info.json must be a JSON object")
        return require(info, "gender", info_path, "info.json"), info_path
