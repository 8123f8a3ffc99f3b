"""EgoBody (Zhang et al., ECCV 2022): per-frame SMPL-X fits of two interacting people.

Format followed: the official release as read by ``sanweiliti/EgoBody``
``release_renderer_kinect.py`` (the README's tree is older: no ``cal_trans/`` level, no split
suffix, interactee only; both are accepted):

* ``smplx_interactee_{train,val,test}/<rec>/body_idx_{i}/results/frame_%05d/000.pkl`` and
  ``smplx_camera_wearer_{split}/<rec>/body_idx_{1-i}/results/frame_%05d/000.pkl``: one pickle
  dict per frame per person, ``transl`` (1,3), ``global_orient`` (1,3), ``body_pose`` (1,63),
  ``betas`` (1,10), ``left/right_hand_pose`` (1,12, **PCA**, ``num_pca_comps=12``,
  ``flat_hand_mean=False``), jaw/eyes, ``expression``; ``pose_embedding``,
  ``camera_rotation``, ``camera_translation``, ``gender`` are skipped as the renderer does;
* ``data_info_release.csv``: ``recording_name, body_idx_0, body_idx_1, body_idx_fpv,
  start_frame, end_frame, scene_name``; ``body_idx_fpv`` = ``"<interactee idx> <gender>"``,
  the camera wearer is ``1 - idx`` with gender ``body_idx_{1-idx}.split(' ')[1]``; frames run
  ``start_frame..end_frame`` inclusive;
* parameters are in the master Kinect (kinect 12) colour-camera frame (OpenCV), metres;
  ``calibrations/<rec>/cal_trans/kinect12_to_world/<scene_name>.json`` = ``{"trans": 4x4}``,
  T_world<-kinect12 into the scene-mesh frame (the renderer applies its inverse to the scene);
* 30 fps (maintainer, issue #6; not stored).

The two persons of a recording are separate sources (each its own folder) and share
``meta["capture"] = <rec>`` so a split keeps them together; ``person`` is 0 in each.

**Unconfirmed:** the up axis of the scene-mesh frame. The best evidence (a third-party
ProtoMotions converter that finds the scanned floor from faces with normal ``n_y > 0.9``) says
y-up, so we apply ``kinect12_to_world`` and then y-up -> z-up. As a guard the adapter fails a
sequence whose body is not upright after that (:func:`~.common.check_upright`, the threshold all
adapters share), naming the convention, instead of storing people lying sideways.

Hands: PCA coefficients cannot be decoded without the licensed SMPL-X model; we pose
:func:`~.common.relaxed_hand_pose`. Missing or non-finite frames are handled as in
:func:`.common.assemble_frames` (short gaps interpolated, too many -> SourceError naming the
folder). Betas (fitted per frame) are averaged. The SMPL fits (``smpl_*``) duplicate the SMPL-X
ones and are not read. Both frame changes turn the body about the posing body's rest pelvis
(:func:`~.common.camera_to_world`), so a stored motion lies in the scene mesh's frame (z up).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from mob_builder.corpora.base import CorpusAdapter, guarded_read, register_corpus
from mob_builder.corpora.common import (
    assemble_frames,
    camera_to_world,
    check_upright,
    read_pca_fit,
    require,
    y_up_to_z_up,
)
from mob_builder.corpora.readers import read_transform
from mob_builder.errors import SourceError
from mob_builder.motion import MotionSequence

FPS = 30.0
ROLES = ("interactee", "camera_wearer")
FOLDER = re.compile(r"^smplx_(interactee|camera_wearer)(?:_(train|val|test))?$")
#: The fits of one person's ``body_idx_<i>`` folder.
MEMBERS = "results/frame_*/000.pkl"
INFO_COLUMNS = ("recording_name", "body_idx_0", "body_idx_1", "body_idx_fpv", "start_frame", "end_frame", "scene_name")


def read_recording_info(root: Path, recording: str, source: Path) -> dict:
    path = Path(root) / "data_info_release.csv"
    if not path.is_file():
        raise SourceError(source, f"no data_info_release.csv at the corpus root ({path}): gender, frame range and "
                                  "scene come from it")

    def load() -> list[dict]:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            return list(csv.DictReader(handle))

    rows = guarded_read(path, load)
    for row in rows:
        if str(row.get("recording_name", "")).strip() == recording:
            for column in INFO_COLUMNS:
                require(row, column, path, "data_info_release.csv row")
            return {k: str(v).strip() for k, v in row.items() if k is not None}
    raise SourceError(source, f"recording {recording!r} is not listed in {path.name}")


def person_gender(info: dict, role: str, body_idx: int, source: Path) -> str:
    """Gender of the person in folder ``body_idx`` by the official renderer's rule."""
    try:
        interactee = int(info["body_idx_fpv"].split(" ")[0])
        genders = {interactee: info["body_idx_fpv"].split()[1],
                   1 - interactee: info[f"body_idx_{1 - interactee}"].split()[1]}
    except (ValueError, IndexError, KeyError):
        raise SourceError(source, f"data_info_release.csv body_idx columns are not '<idx> <gender>': "
                                  f"{info.get('body_idx_0')!r}, {info.get('body_idx_1')!r}, "
                                  f"{info.get('body_idx_fpv')!r}") from None
    expected = interactee if role == "interactee" else 1 - interactee
    if body_idx != expected:
        raise SourceError(source, f"folder body_idx_{body_idx} does not match data_info_release.csv "
                                  f"(the {role} is body_idx_{expected})")
    return genders[expected]


@register_corpus
class EgobodyAdapter(CorpusAdapter):
    name = "egobody"
    family = "smplx"
    native_fps = FPS
    up_axis = "camera"
    # one source per person of a recording: its body_idx_<i> folder
    patterns = (f"smplx_interactee*/*/body_idx_*/{MEMBERS}", f"smplx_camera_wearer*/*/body_idx_*/{MEMBERS}")
    member_glob = MEMBERS
    mirror = True

    def is_source_folder(self, folder: Path) -> bool:
        """Only under ``smplx_<role>[_<split>]`` (the glob also lets ``smplx_interactee_old`` in)."""
        return FOLDER.match(folder.parents[1].name) is not None

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        folder, root = Path(path), Path(root)
        match = FOLDER.match(folder.parents[1].name)
        idx = re.fullmatch(r"body_idx_(\d+)", folder.name)
        if match is None or idx is None:
            raise SourceError(folder, "not a smplx_<role>_<split>/<recording>/body_idx_<i> folder")
        role, split, recording, body_idx = match.group(1), match.group(2), folder.parent.name, int(idx.group(1))
        info = read_recording_info(root, recording, folder)
        gender = person_gender(info, role, body_idx, folder)
        try:
            start, end = int(info["start_frame"]), int(info["end_frame"])
        except ValueError:
            raise SourceError(folder, f"start_frame/end_frame of {recording} are not integers") from None
        if end <= start:
            raise SourceError(folder, f"frame range {start}..{end} of {recording} holds no motion")
        calib = root / "calibrations" / recording
        scene = info["scene_name"]
        candidates = [calib / "cal_trans" / "kinect12_to_world" / f"{scene}.json",
                      calib / "kinect12_to_world" / f"{scene}.json"]
        calib_path = next((p for p in candidates if p.is_file()), None)
        if calib_path is None:
            raise SourceError(folder, f"no kinect12_to_world/{scene}.json under {calib}")
        kinect_to_world = read_transform(calib_path, "kinect12_to_world", key="trans")

        frames, betas, nonfinite = {}, {}, 0
        for number in range(start, end + 1):
            pkl = folder / "results" / f"frame_{number:05d}" / "000.pkl"
            if not pkl.is_file():
                continue  # missing fit: a gap
            fit = read_pca_fit(pkl)
            if fit is None:
                nonfinite += 1
                continue  # a NaN/inf fit: handled as a gap
            frames[number - start], betas[number - start] = fit[:2], fit[2]
        runs = assemble_frames(folder, end - start + 1, frames, FPS)
        out = []
        for run in runs:  # each gap-free run is a sequence; all share the recording's capture (split)
            shapes = np.stack([betas[k] for k in run.kept])
            seq = self.sequence(
                folder, root, poses=run.poses, trans=run.trans, betas=shapes.mean(axis=0), gender=gender,
                meta={"capture": recording, "role": role, "body_idx": body_idx, "split": split or "", "scene": scene,
                      "first_frame": start + run.first, "frames_nonfinite": nonfinite,
                      "hands": "relaxed (PCA coefficients not decoded)",
                      "betas_std_max": float(shapes.std(axis=0).max()), **run.run_meta(len(runs))},
            )
            pelvis = self.rest_pelvis(seq)
            seq = y_up_to_z_up(camera_to_world(seq, kinect_to_world, pelvis), pelvis)
            seq.meta["upright_z"] = check_upright(
                seq, folder, self.name, f"inferred y for the scene frame of {calib_path.name} (kinect12_to_world, "
                                        "then y-up -> z-up)")
            out.append(seq)
        return out
