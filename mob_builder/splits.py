"""Sequence identity and the train/test split.

The split is a pure function of ``(corpus, capture)`` and a held-out fraction: a capture whose
hash position (uniform in ``[0, 1)``) is below the fraction is test. A sequence's mirrored copy
and all persons of one capture share ``capture`` and therefore always land in the same split, so
no augmented or co-captured copy of a test sequence can leak into training.

On a small corpus the paper's 1.4 % holds nothing out (24 demo captures: none).
:func:`held_out_fraction` raises the fraction for one ingest run just enough that the
:data:`MIN_TEST_CAPTURES` lowest-positioned captures are test (one per :data:`CAPTURES_PER_TEST`
captures, at most three): it moves the threshold, never the rule, so a capture is still wholly
in one split. Each sequence's split is written into the store, so stores written before read as
they were.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

#: Default held-out fraction: the paper holds out 1,393 of about 98k sequences (~1.4 %).
DEFAULT_TEST_FRACTION = 0.014
#: At least this many test captures on a corpus that has enough of them (see below)...
MIN_TEST_CAPTURES = 3
#: ... one per this many captures: 8 captures keep 1 test capture, 24 keep 3, 7 or fewer keep none.
CAPTURES_PER_TEST = 8
MIRROR_SUFFIX = "~mirror"


def sequence_id(corpus: str, source: str, person: int = 0, mirrored: bool = False, run: int | None = None) -> str:
    """``'<corpus>/<source>#<person>'``, plus ``'@<run>'`` for one of several gap-free runs of a
    per-frame capture (``run``: the run's first frame slot, so ids do not depend on the other
    runs), plus ``'~mirror'`` for a mirrored copy."""
    part = "" if run is None else f"@{int(run)}"
    return f"{corpus}/{source}#{person}{part}" + (MIRROR_SUFFIX if mirrored else "")


def split_position(corpus: str, capture: str) -> float:
    """The capture's deterministic position in ``[0, 1)`` (sha256 of corpus and capture)."""
    digest = hashlib.sha256(f"{corpus}\x00{capture}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def split_of(corpus: str, capture: str, test_fraction: float = DEFAULT_TEST_FRACTION) -> str:
    """``'test'`` for a deterministic ``test_fraction`` of captures, ``'train'`` otherwise."""
    if not 0.0 <= test_fraction <= 1.0:
        raise ValueError(f"test fraction must be in [0, 1], got {test_fraction}")
    return "test" if split_position(corpus, capture) < test_fraction else "train"


def held_out_fraction(corpus: str, captures: Iterable[str], test_fraction: float = DEFAULT_TEST_FRACTION,
                      min_test: int = MIN_TEST_CAPTURES) -> float:
    """The fraction to split ``captures`` of ``corpus`` with: ``test_fraction``, or just enough
    more that ``min(min_test, len(captures) // CAPTURES_PER_TEST)`` captures are test.

    ``test_fraction == 0`` (nothing held out, asked for) is kept. The raised threshold lies
    half-way between the positions of the last capture it takes and the next one.
    """
    if not 0.0 <= test_fraction <= 1.0:
        raise ValueError(f"test fraction must be in [0, 1], got {test_fraction}")
    positions = sorted({split_position(corpus, c) for c in captures})
    want = min(min_test, len(positions) // CAPTURES_PER_TEST)
    if test_fraction == 0.0 or want == 0 or sum(p < test_fraction for p in positions) >= want:
        return test_fraction
    upper = positions[want] if want < len(positions) else 1.0
    return (positions[want - 1] + upper) / 2.0
