"""The one motion type every adapter produces and every stage consumes."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from mob_builder.conventions import FAMILIES, NUM_POSE_JOINTS
from mob_builder.errors import SourceError
from mob_builder.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
)

GENDERS = ("male", "female", "neutral")
MAX_BETAS = 300
#: A median root speed above a sprint (m/s) means wrong units or a wrong frame rate.
MAX_MEDIAN_SPEED = 12.0
#: A root jump between consecutive frames above this (m) means a corrupt sequence.
MAX_ROOT_JUMP = 1.0


def normalize_gender(value: object, source: str) -> str:
    """Accept ``str``, ``bytes``, 0-d numpy arrays of either, or None ("neutral")."""
    if isinstance(value, np.ndarray):
        value = value.item() if value.shape == () else (value.tolist() or [None])[0]
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    if value is None:
        return "neutral"
    text = str(value).strip().lower()
    if text in ("", "none", "nan", "neutral", "n"):
        return "neutral"
    if text in ("male", "m", "man"):
        return "male"
    if text in ("female", "f", "woman"):
        return "female"
    raise SourceError(source, f"unknown gender {value!r}: expected male, female or neutral")


@dataclass
class MotionSequence:
    """A body-model motion: axis-angle poses plus root translation, in the z-up world.

    Attributes
    ----------
    poses: ``[T, 52, 3]`` float32, axis-angle radians, parent-local. Joint 0 is the global
        root orientation; 1..21 the SMPL body joints; 22..36 left-hand and 37..51 right-hand
        fingers (SMPL-H layout, flat hand mean: zero is a flat hand).
    trans: ``[T, 3]`` float32, metres, the body model's root translation in the world frame
        (z up). As in SMPL, the pelvis sits at ``trans + J0`` where J0 is the body model's
        rest pelvis, and the root orientation turns the body about that pelvis.
    betas: ``[B]`` float32 shape coefficients of the source's body model (B may be 0).
    gender: "male", "female" or "neutral".
    fps: frames per second of ``poses`` and ``trans``.
    family: body-model family of the source: "smpl", "smplh" or "smplx".
    source: source file path (relative to the corpus root where known); named in errors.
    corpus: corpus name ("amass", ...).
    person: index of this person in a multi-person source file (0 otherwise).
    meta: free-form JSON-serialisable notes from the adapter (kept in the build report).
    """

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    gender: str
    fps: float
    family: str
    source: str
    corpus: str = ""
    person: int = 0
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=np.float32)
        self.trans = np.asarray(self.trans, dtype=np.float32)
        self.betas = np.asarray(self.betas, dtype=np.float32).reshape(-1)
        self.gender = normalize_gender(self.gender, self.source)
        self.fps = float(self.fps)
        self.validate()

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps

    def validate(self) -> None:
        """Raise :class:`SourceError` naming ``source`` if any invariant fails."""
        src = self.source
        if self.poses.ndim != 3 or self.poses.shape[1:] != (NUM_POSE_JOINTS, 3):
            raise SourceError(src, f"poses must be [T, {NUM_POSE_JOINTS}, 3], got {list(self.poses.shape)}")
        t = self.poses.shape[0]
        if t < 2:
            raise SourceError(src, f"needs at least 2 frames, got {t}")
        if self.trans.shape != (t, 3):
            raise SourceError(src, f"trans must be [{t}, 3] to match poses, got {list(self.trans.shape)}")
        if self.betas.shape[0] > MAX_BETAS:
            raise SourceError(src, f"betas has {self.betas.shape[0]} entries (at most {MAX_BETAS})")
        if not np.isfinite(self.fps) or self.fps <= 0:
            raise SourceError(src, f"frame rate must be a positive number, got {self.fps}")
        if self.family not in FAMILIES:
            raise SourceError(src, f"family must be one of {FAMILIES}, got {self.family!r}")
        for name in ("poses", "trans", "betas"):
            values = getattr(self, name)
            bad = ~np.isfinite(values)
            if bad.any():
                frames = np.unique(np.nonzero(bad)[0])
                where = f" (first bad frame {frames[0]} of {t})" if name != "betas" else ""
                raise SourceError(src, f"{name} holds {int(bad.sum())} non-finite values{where}")
        if np.abs(self.trans).max() > 1e4:
            raise SourceError(src, f"trans reaches {float(np.abs(self.trans).max()):.0f} m: wrong units (mm?)")
        step = np.linalg.norm(np.diff(self.trans.astype(np.float64), axis=0), axis=1)  # m per frame
        if np.median(step) * self.fps > MAX_MEDIAN_SPEED:
            raise SourceError(src, f"root moves at a median {np.median(step) * self.fps:.0f} m/s "
                                   f"(at {self.fps:g} fps): wrong units (mm or cm?) or wrong frame rate")
        if step.max() > MAX_ROOT_JUMP:
            k = int(np.argmax(step))
            raise SourceError(src, f"root jumps {step[k]:.2f} m between frames {k} and {k + 1}: corrupt or "
                                   "teleporting sequence")

    def replace(self, **changes) -> MotionSequence:
        """A copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def slice(self, start: int, stop: int) -> MotionSequence:
        return self.replace(poses=self.poses[start:stop], trans=self.trans[start:stop])

    def rotate_world(self, rotation: np.ndarray, translation: np.ndarray | None = None, *,
                     pelvis: np.ndarray | None = None) -> MotionSequence:
        """Re-express the motion in another frame: world points map as ``p -> R p + t``.

        ``rotation``: ``[3, 3]``, or ``[T, 3, 3]`` for a frame that moves (FLAG3D's per-frame
        ``Rh``); ``translation``: ``[3]`` or ``[T, 3]`` metres. The root orientation becomes
        ``R @ R_root``. SMPL turns the body about its pelvis ``trans + J0``, not about the origin,
        so the exact change is ``trans -> R (trans + J0) - J0 + t`` with ``pelvis`` = J0 ``[3]``
        of the body that will pose the motion (see :meth:`CorpusAdapter.rest_pelvis
        <mob_builder.corpora.base.CorpusAdapter.rest_pelvis>`): every vertex of the posed body
        then lands at ``R v + t``. Without ``pelvis`` the root is turned about the origin
        (``R trans + t``), which displaces the posed body by ``(R - I) J0``.
        """
        rotation = np.asarray(rotation, dtype=np.float64)
        poses = self.poses.copy()
        root = axis_angle_to_matrix(poses[:, 0].astype(np.float64))
        poses[:, 0] = matrix_to_axis_angle(rotation @ root).astype(np.float32)
        j0 = np.zeros(3) if pelvis is None else np.asarray(pelvis, dtype=np.float64).reshape(3)
        pivot = self.trans.astype(np.float64) + j0
        trans = np.einsum("...ij,...j->...i", rotation, pivot) - j0
        if translation is not None:
            trans = trans + np.asarray(translation, dtype=np.float64)
        return self.replace(poses=poses, trans=trans.astype(np.float32))

def from_flat_poses(
    poses: np.ndarray,
    family: str,
    source: str,
) -> np.ndarray:
    """Map a source's flat axis-angle pose matrix ``[T, P]`` to the stored ``[T, 52, 3]`` layout.

    ``P = 72`` (SMPL: root, 21 body, 2 SMPL hand joints dropped), ``156`` (SMPL-H: root, 21
    body, 30 fingers), ``165`` (SMPL-X: root, 21 body, jaw, 2 eyes dropped, 30 fingers), or
    ``66`` (body only). Raises :class:`SourceError` for any other width.
    """
    poses = np.asarray(poses)
    if poses.ndim != 2:
        raise SourceError(source, f"poses must be a [T, P] matrix, got shape {list(poses.shape)}")
    t, p = poses.shape
    out = np.zeros((t, NUM_POSE_JOINTS, 3), dtype=np.float32)
    if p == 156 or (p == 165 and family == "smplx"):
        body = poses[:, :66]
        hands = poses[:, 66:156] if p == 156 else poses[:, 75:165]
        out[:, :22] = body.reshape(t, 22, 3)
        out[:, 22:] = hands.reshape(t, 30, 3)
    elif p in (72, 66):
        out[:, :22] = poses[:, :66].reshape(t, 22, 3)
    else:
        raise SourceError(
            source,
            f"poses has {p} values per frame for family {family!r}: expected 72 (SMPL), "
            "156 (SMPL-H), 165 (SMPL-X) or 66 (body only)",
        )
    return out
