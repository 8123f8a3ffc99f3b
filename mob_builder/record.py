"""The types a processed sequence travels in: how volumes are made (:class:`VoxelSpec`) and a
MOB sample (:class:`SequenceRecord`). Types only: :mod:`mob_builder.process` makes records,
:mod:`mob_builder.store.writer` stores them, :mod:`mob_builder.mirror` mirrors them."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mob_builder.conventions import DEFAULT_PADDING, DEFAULT_UNIT, TARGET_FPS
from mob_builder.grid import MAX_VOXELS, VoxelGrid
from mob_builder.motion import MotionSequence


@dataclass(frozen=True)
class VoxelSpec:
    """How sequence volumes are made. ``unit`` and ``padding`` in metres.

    The frame rate is not a setting: every sequence is stored at
    :data:`~mob_builder.conventions.TARGET_FPS`, which :meth:`to_dict` records as ``fps``.
    """

    unit: float = DEFAULT_UNIT
    padding: float = DEFAULT_PADDING
    max_voxels: int = MAX_VOXELS

    def to_dict(self) -> dict:
        """The store's ``voxel_spec`` attribute (``fps`` included, as every store has it)."""
        return {"unit": self.unit, "padding": self.padding, "fps": TARGET_FPS, "max_voxels": self.max_voxels}


@dataclass
class SequenceRecord:
    """A MOB sample: motion at 30 FPS on the floor, its joints, and its scene volume.

    motion: the sequence at ``TARGET_FPS``, z up, translated so the lowest vertex of all frames
        is at z = 0.
    joints: ``[T, 22, 3]`` float32 metres, world, the posed body's SMPL joints.
    grid: where ``scene`` sits.
    scene: ``[X, Y, Z]`` bool, True = solid (space the body never entered).
    info: provenance and diagnostics (body model, floor shift, unbalanced columns...).
    """

    motion: MotionSequence
    joints: np.ndarray
    grid: VoxelGrid
    scene: np.ndarray
    info: dict = field(default_factory=dict)
