"""Faithful corpus fixtures: one module per corpus, each writing a few files in exactly the
official release layout (keys, dtypes, shapes, nesting, frame, units) of that corpus.

Every fixture encodes a *known* motion (:class:`Reference`: an upright person walking in the
z-up world, SMPL-X-style parameters) into the corpus's native conventions (y-up, camera frame,
rotation matrices, scaled translation...). The contract test reads it back through the
adapter and checks that the adapter undoes exactly those conventions.

A fixture module declares what it writes and what the adapter must recover in one
:class:`CorpusFixture` named ``FIXTURE`` (an unknown field is a ``TypeError`` at import, a
missing ``FIXTURE`` an error in :func:`fixtures`); everything else in the module is its own.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from mob_builder.rotations import (
    axis_angle_to_matrix,
    body_root_rotation,
    matrix_to_axis_angle,
)

#: Forward frame changes, written here from the releases' own statements (not taken from the
#: adapters, so that a wrong constant in an adapter fails the contract test).
#: z-up world -> a y-up frame (y is world +z, z is world -y; "Y up, -Z forward" frames face +y).
WORLD_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: y-up frame -> OpenCV camera axes (x right, y down, z forward): y and z flip.
Y_UP_TO_OPENCV = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


@lru_cache(maxsize=1)
def posing_pelvis() -> np.ndarray:
    """J0 ``[3]`` of the body the adapters pose with by default (the mannequin): the pivot that makes
    a fixture's frame change exact (``Reference.transformed``), read from the body model itself."""
    from mob_builder.body.mannequin_body import MannequinBody

    return np.asarray(MannequinBody().rest_pelvis(None), dtype=np.float64)


@dataclass
class Reference:
    """A known motion in MOB's z-up world.

    global_orient [T, 3] axis-angle (body to z-up world), body_pose [T, 21, 3],
    hand_pose [T, 30, 3] (left then right, flat-hand-mean convention), transl [T, 3] metres,
    betas [B], gender, fps.
    """

    global_orient: np.ndarray
    body_pose: np.ndarray
    hand_pose: np.ndarray
    transl: np.ndarray
    betas: np.ndarray
    gender: str
    fps: float
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return self.transl.shape[0]

    def flat(self, width: int = 156) -> np.ndarray:
        """SMPL-H ``[T, 156]`` / SMPL-X ``[T, 165]`` (zero jaw, eyes) / SMPL ``[T, 72]`` poses."""
        t = self.num_frames
        body = np.concatenate([self.global_orient, self.body_pose.reshape(t, 63)], axis=1)
        if width == 156:
            return np.concatenate([body, self.hand_pose.reshape(t, 90)], axis=1)
        if width == 165:
            return np.concatenate([body, np.zeros((t, 9)), self.hand_pose.reshape(t, 90)], axis=1)
        if width == 72:
            return np.concatenate([body, np.zeros((t, 6))], axis=1)
        raise ValueError(width)

    def orient_matrices(self) -> np.ndarray:
        return axis_angle_to_matrix(self.global_orient)

    def transformed(self, rotation: np.ndarray, translation=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
        """(global_orient, transl) after the world change ``p -> R p + t`` (e.g. world -> camera),
        exact for the posed body: its pelvis ``transl + J0`` maps to ``R (transl + J0) + t``, with
        J0 of the default posing body (:func:`posing_pelvis`), so every vertex maps by ``R v + t``."""
        orient = matrix_to_axis_angle(rotation @ self.orient_matrices())
        j0 = posing_pelvis()
        transl = (self.transl + j0) @ np.asarray(rotation).T + np.asarray(translation) - j0
        return orient, transl


def walking_reference(rng: np.random.Generator, fps: float, num_frames: int = 24, gender: str = "male",
                      num_betas: int = 10, heading: float | None = None, start=(0.0, 0.0)) -> Reference:
    """An upright person (arms lowered) walking about 1 m/s along ``heading`` in the z-up world."""
    heading = rng.uniform(-np.pi, np.pi) if heading is None else heading
    t = np.arange(num_frames) / fps
    yaw = heading + 0.2 * np.sin(2 * np.pi * 0.5 * t)
    root = body_root_rotation(yaw)
    body = rng.normal(scale=0.08, size=(num_frames, 21, 3))
    body[:, 15, 2] -= 1.2  # left shoulder (body joint 16): arm down
    body[:, 16, 2] += 1.2  # right shoulder
    phase = 2 * np.pi * 1.8 * t
    body[:, 0, 0] += -0.4 * np.sin(phase)  # left hip
    body[:, 1, 0] += 0.4 * np.sin(phase)  # right hip
    direction = np.stack([np.cos(heading), np.sin(heading)])
    transl = np.zeros((num_frames, 3))
    transl[:, :2] = np.asarray(start) + direction[None] * t[:, None]
    transl[:, 2] = 0.9 + 0.02 * np.sin(2 * phase)
    hands = rng.normal(scale=0.1, size=(num_frames, 30, 3))
    return Reference(global_orient=matrix_to_axis_angle(root), body_pose=body, hand_pose=hands, transl=transl,
                     betas=rng.normal(scale=0.5, size=num_betas), gender=gender, fps=fps)


def write_pickle(path, data: object, protocol: int = 2):
    """Pickle ``data`` to ``path`` (folders created); protocol 2 as Python 2-era releases wrote."""
    import pickle
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        pickle.dump(data, handle, protocol=protocol)
    return path


@dataclass(frozen=True)
class CorpusFixture:
    """One corpus's fixture: how to write it, and what the contract tests expect of its adapter.

    * ``corpus``: the registry name (:func:`mob_builder.corpora.get_corpus`);
    * ``references(rng) -> list[list[Reference]]``: the motions it writes, one inner list per
      source (one Reference per person) at the corpus's native frame rate;
    * ``write(root, references) -> list[Path]``: writes sources under the corpus root ``root``
      (one source per reference group) and returns what ``adapter.discover(root)`` must find;
    * ``bad``: ``{name: (writer(root) -> Path, expected reason substring)}`` bad-input variants;
    * ``persons``: sequences (persons) each source holds, in ``write`` order: one number for
      every source, or one per source (CHI3D: a two-person file, then a legacy one-person one);
    * ``families``: body-model families the adapter may report where a corpus mixes them
      (``None``: only the adapter's own ``family``);
    * ``check_hands``: ``False`` where the format cannot carry full hand poses (PCA hands, SMPL);
    * ``gender_stored``: ``False`` where the files store no gender to check;
    * ``skipped``: names of files ``discover()`` finds that hold no motion (``SkippedSource``);
    * ``options``: the corpus-wide options the adapter is made with (``None``: its defaults).
    """

    corpus: str
    references: Callable[[np.random.Generator], list[list[Reference]]]
    write: Callable[[Path, list[list[Reference]]], list[Path]]
    bad: Mapping[str, tuple[Callable[[Path], Path], str]] = field(default_factory=dict)
    persons: int | tuple[int, ...] = 1
    families: tuple[str, ...] | None = None
    check_hands: bool = True
    gender_stored: bool = True
    skipped: tuple[str, ...] = ()
    options: Mapping[str, object] | None = None

    def persons_per_source(self, sources: int) -> tuple[int, ...]:
        """The declared person count of each of ``sources`` written sources."""
        if isinstance(self.persons, int):
            return (self.persons,) * sources
        if len(self.persons) != sources:
            raise ValueError(f"{self.corpus}: persons declares {len(self.persons)} sources, it wrote {sources}")
        return tuple(self.persons)


#: Module attributes the fixtures used to declare their contract with; now fields of FIXTURE.
_OLD_CONTRACT_NAMES = ("CORPUS", "PERSONS", "OPTIONS", "SKIPPED", "FAMILIES", "CHECK_HANDS", "GENDER_STORED")


def fixtures() -> dict[str, CorpusFixture]:
    """Every fixture module's :class:`CorpusFixture`, by corpus name.

    Each module must define ``FIXTURE``; one that still declares its contract as module
    attributes (``PERSONS = 2``, ...) is refused rather than silently read with defaults.
    """
    out = {}
    for info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{info.name}")
        fixture = getattr(module, "FIXTURE", None)
        if not isinstance(fixture, CorpusFixture):
            raise TypeError(f"{module.__name__} must define FIXTURE = CorpusFixture(...)")
        stale = [name for name in _OLD_CONTRACT_NAMES if hasattr(module, name)]
        if stale:
            raise TypeError(f"{module.__name__}: {', '.join(stale)} belong in its CorpusFixture")
        if fixture.corpus in out:
            raise TypeError(f"{module.__name__}: a second fixture for corpus {fixture.corpus!r}")
        out[fixture.corpus] = fixture
    return out
