"""The demo corpus: which motions, at which rates, by which subjects, seeded how.

:func:`demo_motion` builds one motion of a kind (its pose from the kind's module, its root
heading and start, its root translation from :func:`~mob_builder.demo.planting.plant`);
:func:`write_demo_corpus` lays ``n`` of them out as an AMASS sub-dataset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mob_builder.demo.amass_files import NUM_BETAS, motion_arrays, write_motion, write_shape
from mob_builder.demo.body import DemoBody
from mob_builder.demo.crouches import crouch
from mob_builder.demo.parts import Pose, stand
from mob_builder.demo.planting import plant
from mob_builder.demo.reaches import reach
from mob_builder.demo.sits import sit
from mob_builder.demo.turns import turn
from mob_builder.demo.walks import WALK_KINDS, walk
from mob_builder.rotations import body_root_rotation

#: Motion kinds, in the order files cycle through them.
KINDS: tuple[str, ...] = (
    "walk_straight", "walk_arc", "walk_scurve", "turn_in_place", "sit_stand", "crouch", "reach",
)
#: Frame rates files cycle through (AMASS archives use all of these).
FRAME_RATES: tuple[float, ...] = (120.0, 100.0, 60.0, 59.94, 250.0, 30.0, 24.0)
#: Duration range (seconds) drawn per kind.
DURATIONS: dict[str, tuple[float, float]] = {
    "walk_straight": (4.0, 8.0), "walk_arc": (5.0, 8.0), "walk_scurve": (5.0, 8.0),
    "turn_in_place": (3.0, 6.0), "sit_stand": (5.0, 8.0), "crouch": (3.5, 6.5),
    "reach": (3.0, 7.0),
}
NUM_SUBJECTS = 4
SUBJECT_GENDERS: tuple[str, ...] = ("female", "male", "female", "male")


def demo_motion(kind: str, rng: np.random.Generator, fps: float, duration: float, *,
                betas: np.ndarray | None = None, gender: str = "female",
                body: DemoBody | None = None) -> dict[str, np.ndarray]:
    """One motion of ``kind`` (see :data:`KINDS`) as a dict of AMASS SMPL-H arrays.

    ``rng`` drives every random choice (same state, same arrays). ``duration`` is seconds
    (``T = round(duration * fps) + 1`` frames). Keys (:func:`~mob_builder.demo.amass_files.motion_arrays`):
    ``poses`` float64 ``[T, 156]``, ``trans`` float64 ``[T, 3]``, ``betas`` float64 ``[16]``
    (zeros unless given), ``gender`` 0-d str array, ``mocap_framerate`` 0-d float64, ``dmpls``
    float64 ``[T, 8]`` zeros. The person starts at a random heading and position; the lowest
    vertex of ``body`` (a new :class:`DemoBody`, the embedded mannequin, when ``None``) lies
    on ``z = 0`` in every frame.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown demo motion kind {kind!r}; choose one of {KINDS}")
    if duration < 2.0 or fps <= 0:
        raise ValueError(f"need duration >= 2 s and fps > 0, got {duration} s at {fps} FPS")
    body = DemoBody() if body is None else body
    frames = int(round(duration * fps)) + 1
    t = np.arange(frames) / fps
    pose = Pose(frames)
    hang = stand(pose, rng, frames)
    # each kind poses the body in its own frame and returns the heading change (rad) per frame
    if kind in WALK_KINDS:
        heading = walk(kind, rng, t, pose, body.legs)
    elif kind == "turn_in_place":
        heading = turn(rng, t, pose)
    elif kind == "sit_stand":
        heading = sit(rng, t, pose)
    elif kind == "crouch":
        heading = crouch(rng, t, pose)
    else:
        heading = reach(rng, t, pose, hang)
    heading0 = rng.uniform(0.0, 2.0 * np.pi)
    start = rng.uniform(-2.0, 2.0, size=2)
    pelvis = pose.rot[:, 0].copy()  # body-frame pelvis tilt set by the motion
    pose.rot[:, 0] = body_root_rotation(heading0 + heading) @ pelvis
    poses = pose.flat()
    trans = plant(poses, fps, body=body.model, source=f"demo:{kind}")
    trans[:, :2] += start
    return motion_arrays(poses, trans, fps, betas, gender)


def write_demo_corpus(out_dir: Path, n: int = 24, seed: int = 0, body: DemoBody | None = None) -> list[Path]:
    """Write ``n`` AMASS-format motion files (plus one ``shape.npz`` per subject) under ``out_dir``.

    File ``i`` is kind ``KINDS[i % 7]`` in folder ``DemoSubject{i % 4 + 1:02d}`` at frame rate
    ``FRAME_RATES[(i + i // 7) % 7]``; files with ``i % 3 == 2`` name the rate
    ``mocap_frame_rate`` (newer AMASS releases), files with ``i % 5 == 2`` store gender as
    bytes (``b'male'``), as some AMASS archives do. Each file draws from its own generator
    seeded by ``(seed, i)``, so the same ``(n, seed)`` always gives identical arrays and file
    ``i`` does not depend on ``n``. ``body`` (default: a new :class:`DemoBody` for this call)
    poses every motion. Returns the motion file paths in file order.
    """
    out_dir = Path(out_dir)
    body = DemoBody() if body is None else body
    subjects = min(NUM_SUBJECTS, max(n, 1))
    subject_betas = [np.random.default_rng([seed, 0, s]).normal(0.0, 1.0, NUM_BETAS) for s in range(subjects)]
    counts: dict[str, int] = {}
    paths: list[Path] = []
    for s in range(subjects):
        folder = out_dir / f"DemoSubject{s + 1:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        write_shape(folder / "shape.npz", subject_betas[s], SUBJECT_GENDERS[s])
    for i in range(n):
        rng = np.random.default_rng([seed, 1, i])
        kind = KINDS[i % len(KINDS)]
        subject = i % subjects
        fps = FRAME_RATES[(i + i // len(KINDS)) % len(FRAME_RATES)]
        duration = float(rng.uniform(*DURATIONS[kind]))
        gender = SUBJECT_GENDERS[subject]
        arrays = demo_motion(kind, rng, fps, duration, betas=subject_betas[subject], gender=gender, body=body)
        counts[kind] = counts.get(kind, 0) + 1
        path = out_dir / f"DemoSubject{subject + 1:02d}" / f"{kind}_{counts[kind]:02d}_poses.npz"
        paths.append(write_motion(path, arrays, new_rate_key=i % 3 == 2, bytes_gender=i % 5 == 2))
    return paths
