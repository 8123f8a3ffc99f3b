"""Sequence identity and the train/test split.

The split is a pure function of ``(corpus, capture)``: a sequence's mirrored copy and all
persons of one capture share ``capture`` and therefore always land in the same split, so no
augmented or co-captured copy of a test sequence can leak into training.
"""

from __future__ import annotations

import hashlib

#: Default held-out fraction: the paper holds out 1,393 of about 98k sequences (~1.4 %).
DEFAULT_TEST_FRACTION = 0.014
MIRROR_SUFFIX = "~mirror"


def sequence_id(corpus: str, source: str, person: int = 0, mirrored: bool = False, run: int | None = None) -> str:
    """``'<corpus>/<source>#<person>'``, plus ``'@<run>'`` for one of several gap-free runs of a
    per-frame capture (``run``: the run's first frame slot, so ids do not depend on the other
    runs), plus ``'~mirror'`` for a mirrored copy."""
    part = "" if run is None else f"@{int(run)}"
    return f"{corpus}/{source}#{person}{part}" + (MIRROR_SUFFIX if mirrored else "")


def split_of(corpus: str, capture: str, test_fraction: float = DEFAULT_TEST_FRACTION) -> str:
    """``'test'`` for a deterministic ``test_fraction`` of captures, ``'train'`` otherwise."""
    if not 0.0 <= test_fraction <= 1.0:
        raise ValueError(f"test fraction must be in [0, 1], got {test_fraction}")
    digest = hashlib.sha256(f"{corpus}\x00{capture}".encode()).digest()
    position = int.from_bytes(digest[:8], "big") / 2.0**64  # uniform in [0, 1)
    return "test" if position < test_fraction else "train"
