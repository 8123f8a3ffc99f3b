"""Text columns of schema v2 in a core Zarr v3 data type: each row's UTF-8 bytes in one row of a
``uint8`` array ``[S, L]``, zero-padded to the longest row (see :mod:`mob_builder.store.schema`).

Why this encoding (and not bytes plus offsets, or JSON in the attributes): one array per column,
like every other column, readable as a plain 2-D ``uint8`` array by any Zarr v3 reader and decoded
with one line (``bytes(row).rstrip(b"\\0").decode()``); zstd squeezes the padding to almost nothing.
The cost: a text may not hold the NUL character, which no id, path, hash or name of ours does.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mob_builder.errors import StoreError

#: numpy's variable-width string dtype: what zarr-python returns for v1's ``string`` arrays, so
#: both versions decode to the same Python values.
TEXT_DTYPE = np.dtypes.StringDType()


def encode_text(values: Sequence[str], what: str = "text") -> np.ndarray:
    """``[S]`` strings -> ``[S, L]`` uint8 (UTF-8, zero-padded, ``L`` the longest row, at least 1).

    :class:`StoreError` naming ``what`` for a text holding NUL (it would not decode back)."""
    encoded = [str(v).encode("utf-8") for v in values]
    for i, raw in enumerate(encoded):
        if b"\0" in raw:
            raise StoreError(f"{what} row {i}: text holds a NUL character, which a stored text column cannot")
    width = max([1] + [len(raw) for raw in encoded])
    out = np.zeros((len(encoded), width), dtype=np.uint8)
    for i, raw in enumerate(encoded):
        out[i, : len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    return out


def decode_text(rows: np.ndarray, what: str = "text") -> np.ndarray:
    """``[S, L]`` uint8 -> ``[S]`` strings (:data:`TEXT_DTYPE`): inverse of :func:`encode_text`.

    :class:`StoreError` naming ``what`` when the array is not 2-D uint8 or a row is not UTF-8."""
    rows = np.asarray(rows)
    if rows.ndim != 2 or rows.dtype != np.uint8:
        raise StoreError(f"{what}: a text column is [S, L] uint8, found {list(rows.shape)} {rows.dtype}")
    out = []
    for i, row in enumerate(rows):
        try:
            out.append(row.tobytes().rstrip(b"\0").decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise StoreError(f"{what} row {i}: not UTF-8 ({exc.reason} at byte {exc.start})") from None
    return np.array(out, dtype=TEXT_DTYPE)


def as_text(values: np.ndarray) -> np.ndarray:
    """A v1 text column as read by zarr-python, in :data:`TEXT_DTYPE` (whatever zarr returned)."""
    return np.asarray(values).astype(TEXT_DTYPE)
