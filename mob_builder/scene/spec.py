"""Field parsers for scene specs (YAML scenes, moving-part motions): one place that says what a
number, a vector and a mapping of known keys must be, and names the field when they are not.

Every parser raises :class:`~mob_builder.scene.base.SceneError` with ``where`` (the field's
path, e.g. ``scene.yaml: moving[0].motion.speed``) at the start of its message.
"""

from __future__ import annotations

import math

import numpy as np

from mob_builder.scene.base import SceneError


def finite_number(value, where: str) -> float:
    """``value`` as a finite float (``bool`` is not a number here: ``true`` in YAML is a slip)."""
    if isinstance(value, bool):
        raise SceneError(f"{where}: expected a number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer past float range
        raise SceneError(f"{where}: expected a number, got {_short(value)}") from None
    if not math.isfinite(out):
        raise SceneError(f"{where}: expected a finite number, got {_short(value)}")
    return out


def finite_vector(value, n: int, where: str) -> np.ndarray:
    """``value`` as ``[n]`` finite float64 (no booleans among them)."""
    if isinstance(value, bool) or (isinstance(value, (list, tuple)) and any(isinstance(v, bool) for v in value)):
        raise SceneError(f"{where}: expected {n} numbers, got {_short(value)}")
    try:
        out = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        raise SceneError(f"{where}: expected {n} numbers, got {_short(value)}") from None
    if out.shape != (n,) or not np.isfinite(out).all():
        raise SceneError(f"{where}: expected {n} finite numbers, got {_short(value)}")
    return out


def spec_keys(spec, allowed: set[str], where: str, required: tuple[str, ...] = ()) -> dict:
    """``spec`` itself once it is a mapping with no key outside ``allowed`` and every ``required`` one."""
    if not isinstance(spec, dict):
        raise SceneError(f"{where}: expected a mapping, got {type(spec).__name__}")
    unknown = sorted(set(spec) - allowed, key=repr)  # YAML keys need not be strings
    if unknown:
        raise SceneError(f"{where}: unknown key(s) {_short(unknown)}; allowed: {sorted(allowed)}")
    missing = [k for k in required if k not in spec]
    if missing:
        raise SceneError(f"{where}: missing key(s) {missing}")
    return spec


def _short(value, limit: int = 120) -> str:
    """``repr(value)``, cut to ``limit`` characters (a YAML value can be a megabyte long)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."
