"""CIRCLE fixture: ``CIRCLE_movement/<subject>/<scene_task>/<n>/<seq>/<seq>.npz`` (AMASS-style
SMPL-X: ``poses`` [N,165], ``trans`` [N,3], ``betas`` [16], ``gender``, ``mocap_frame_rate``)
beside ``vr_data.json``, as in ``Stanford-TML/circle_dataset`` (README, renderer, issue #6).
The reference is written in the release's y-up, -Z forward frame. The first take is written the
way MoSh++ writes it (every key of its npz, a ``male_stagei.npz`` beside it: skipped); the second
uses the 156-wide / 10-beta variant that the renderer's slicing also reads.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tests.corpus_fixtures import WORLD_TO_Y_UP, CorpusFixture, Reference, walking_reference
from tests.corpus_fixtures.amass import mosh_amass_npz

FPS = 120.0


def references(rng: np.random.Generator) -> list[list[Reference]]:
    return [[walking_reference(rng, FPS, 40, "male", 16)], [walking_reference(rng, FPS, 30, "female", 10)]]


def _write(folder: Path, ref: Reference, width: int = 165, rate: object = None, drop: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    orient, trans = ref.transformed(WORLD_TO_Y_UP)  # z-up world -> the release's y-up frame
    poses = ref.flat(width)
    poses[:, :3] = orient
    arrays = dict(gender=np.array(ref.gender), mocap_frame_rate=np.array(ref.fps if rate is None else rate),
                  betas=ref.betas.astype(np.float64), poses=poses.astype(np.float64), trans=trans.astype(np.float64))
    arrays.pop(drop, None)
    path = folder / f"{folder.name}.npz"
    np.savez(path, **arrays)
    write_vr_data(folder, ref)
    return path


def write_vr_data(folder: Path, ref: Reference) -> None:
    count = int(round(ref.num_frames * 0.97))  # VR samples do not match the npz frames (issue #6)
    vr = {"data": [[0 if i == 0 else 8.333, [0.0, 1.6, 0.0], [0.0, 0.0, 0.0, 1.0]] for i in range(count)],
          "goal": [0.3, 1.0, -0.5], "target_bone": "RightHand", "bvh_trim_indices": [0, ref.num_frames]}
    (folder / "vr_data.json").write_text(json.dumps(vr))


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    movement = root / "CIRCLE_movement"
    # the first take as MoSh++ writes it (every key of its npz, the stage-I file beside it)
    a, _ = mosh_amass_npz(movement / "s2" / "bathroom1_lights_1_bathroom1" / "0" / "000_transition",
                          "000_transition", refs[0][0], WORLD_TO_Y_UP)
    write_vr_data(a.parent, refs[0][0])
    b = _write(movement / "s1" / "kitchen2_task_3_kitchen2" / "1" / "004_reach", refs[1][0], width=156)
    return [a, b]


def _bad_ref() -> Reference:
    return walking_reference(np.random.default_rng(3), FPS, 12)


def _bad_missing_key(root: Path) -> Path:
    return _write(root / "CIRCLE_movement" / "s3" / "bedroom1_task_1_bedroom1" / "0" / "001_reach", _bad_ref(),
                  drop="trans")


def _bad_rate(root: Path) -> Path:
    return _write(root / "CIRCLE_movement" / "s3" / "bedroom1_task_1_bedroom1" / "0" / "002_reach", _bad_ref(),
                  rate=0.0)


def _bad_truncated(root: Path) -> Path:
    path = _write(root / "CIRCLE_movement" / "s3" / "bedroom1_task_1_bedroom1" / "0" / "003_reach", _bad_ref())
    path.write_bytes(path.read_bytes()[:300])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'trans'"),
    "wrong_rate": (_bad_rate, "mocap_frame_rate must be one positive number"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="circle",
    references=references,
    write=write,
    bad=BAD,
    skipped=("male_stagei.npz",),  # MoSh++'s stage-I file beside the first take: no motion
)
