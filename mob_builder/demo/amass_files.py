"""Motion and shape arrays in AMASS's exact SMPL-H npz layout, and writing them.

A ``*_poses.npz`` holds exactly AMASS's keys, in AMASS's order: ``trans`` float64 ``[T, 3]``
(metres, z up), ``gender`` (0-d ``str`` array, or 0-d ``bytes`` array as some AMASS archives
ship it), ``mocap_framerate`` 0-d float64 (or the newer name ``mocap_frame_rate``), ``betas``
float64 ``[16]``, ``dmpls`` float64 ``[T, 8]`` (zeros) and ``poses`` float64 ``[T, 156]``
(root 3 + body 63 + hands 90, axis-angle, flat hand mean). A subject's ``shape.npz`` holds
only ``betas`` float64 ``[16]`` and ``gender``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

NUM_BETAS = 16
NUM_DMPLS = 8
#: The two names AMASS releases give the frame rate: older archives, newer ones.
RATE_KEYS: tuple[str, str] = ("mocap_framerate", "mocap_frame_rate")


def motion_arrays(poses: np.ndarray, trans: np.ndarray, fps: float, betas: np.ndarray | None,
                  gender: str) -> dict[str, np.ndarray]:
    """AMASS motion arrays (keys and dtypes above, older rate name, ``str`` gender) for
    ``poses`` ``[T, 156]`` and ``trans`` ``[T, 3]`` at ``fps``; ``betas`` ``None`` gives zeros."""
    frames = poses.shape[0]
    betas = np.zeros(NUM_BETAS) if betas is None else np.asarray(betas, dtype=np.float64)
    return {
        "trans": trans.astype(np.float64),
        "gender": np.array(gender),
        RATE_KEYS[0]: np.array(float(fps), dtype=np.float64),
        "betas": betas.astype(np.float64),
        "dmpls": np.zeros((frames, NUM_DMPLS), dtype=np.float64),
        "poses": poses,
    }


def write_motion(path: Path, arrays: dict[str, np.ndarray], *, new_rate_key: bool = False,
                 bytes_gender: bool = False) -> Path:
    """Write :func:`motion_arrays` output to ``path`` as AMASS does, optionally with the newer
    rate name (``mocap_frame_rate``) or the gender as a 0-d ``bytes`` array (``b'male'``).
    Key order is kept, so files differ only in what the variant names."""
    arrays = dict(arrays)
    if bytes_gender:
        arrays["gender"] = np.array(str(arrays["gender"]).encode("ascii"))  # 0-d |S array
    if new_rate_key:
        arrays = {(RATE_KEYS[1] if k == RATE_KEYS[0] else k): v for k, v in arrays.items()}
    np.savez(path, **arrays)
    return path


def write_shape(path: Path, betas: np.ndarray, gender: str) -> Path:
    """A subject's ``shape.npz``: ``betas`` float64 ``[16]`` and ``gender``, no motion."""
    np.savez(path, betas=np.asarray(betas).astype(np.float64), gender=np.array(gender))
    return path
