"""MOB store schema, version 2 (and 1, still read): the public contract of every store we write.

A store is a Zarr v3 group::

    STORE/                      root group
      zarr.json                 attrs: mob_schema_version, mob (conventions, voxel spec),
                                mob_index (committed shards), mob_build_report
      shards/<name>/            one immutable shard: a batch of sequences written by one task
        sequence/<column>       one row per sequence                  [S] or [S, k]
        frame/<column>          all frames of the shard, concatenated  [N, ...]
        occupancy/bits          bit-packed scene volumes, concatenated [M] uint8

Only shards listed in ``mob_index`` are part of the store: a shard is written completely
by its task, then the driver lists it (one atomic rewrite of the root ``zarr.json``).
Anything else under ``shards/`` is a leftover of an interrupted build and is ignored by
readers and removed by the next build.

Sequence ``s`` of a shard owns frames ``frame_offset[s] : frame_offset[s] + frame_count[s]``
of every ``frame/*`` array, and bytes ``occ_offset[s] : occ_offset[s] + occ_nbytes[s]`` of
``occupancy/bits``, which unpack (``numpy.unpackbits``, big bit order, C order) to a bool
volume of shape ``occ_shape[s]`` whose voxel ``(0, 0, 0)`` has its min corner at
``occ_origin[s]`` metres and whose voxels are ``occ_unit[s]`` metres wide. ``True`` = solid.

Training windows (``mob-builder windows``) add ``shards/<name>/windows/`` (one row per window,
``W``, and per run, ``R``: one sequence at one 10 FPS phase offset, its windows contiguous in step
order) with per-shard sums in ``windows/stats/``, and the root statistics group ``stats/``.

Versions. Schema v2 uses core Zarr v3 data types only, so any Zarr v3 implementation
(zarr-python, tensorstore, zarrs, zarr.js) reads every array. The one difference from v1 is the
text columns (dtype ``str`` below): v1 stored ``sequence/<name>`` with zarr-python's ``string``
data type (``vlen-utf8`` codec, an extension other readers reject); v2 stores
``sequence/<name>.utf8``, a ``uint8`` array ``[S, L]`` holding each row's UTF-8 bytes padded with
zero bytes to the longest row (``L >= 1``; text never holds a NUL character). Each shard records
its own version in its ``mob_shard`` attributes (absent: 1), so a store that ``mob-builder
upgrade`` was interrupted in reads shard by shard; the root's ``mob_schema_version`` is raised
to 2 once every shard is. Readers take both; writers extend a store in its own version.

This module is the single description of those arrays: the writers, the validator, the loader's
checks and the README tables are all generated from :data:`SEQUENCE_COLUMNS`,
:data:`FRAME_COLUMNS`, :func:`window_columns`, :data:`RUN_COLUMNS` and :func:`stats_columns`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from mob_builder.conventions import GOAL_JOINTS, TARGET_FPS

SCHEMA_VERSION = 2
#: Versions this package reads (and extends, in their own encoding).
READABLE_VERSIONS = (1, 2)
#: Name suffix of a text column's array in schema v2 (``sequence/sequence_id.utf8``).
TEXT_SUFFIX = ".utf8"
SHARDS_GROUP = "shards"
SEQUENCE_GROUP = "sequence"
FRAME_GROUP = "frame"
OCCUPANCY_GROUP = "occupancy"
OCCUPANCY_BITS = "bits"

ATTR_VERSION = "mob_schema_version"
ATTR_META = "mob"
ATTR_INDEX = "mob_index"
ATTR_REPORT = "mob_build_report"
ATTR_SHARD = "mob_shard"

#: Default names of a shard's windows group and of the root statistics group (a rebuild writes
#: ``<name>.<6 hex>`` beside them, see :mod:`mob_builder.store.windows`), and their attributes.
WINDOWS_GROUP = "windows"
STATS_GROUP = "stats"
ATTR_WINDOWS = "mob_windows"
ROOT_STATS_ATTR = "mob_window_stats"

#: Frames per chunk of ``frame/*`` arrays (a 4096-frame chunk of poses is 2.5 MB raw).
FRAME_CHUNK = 4096
#: Bytes per chunk of ``occupancy/bits``.
BITS_CHUNK = 1 << 20
#: Rows per chunk of ``windows/*`` arrays (an 8192-window chunk of y is 9.3 MB raw).
WINDOW_CHUNK = 8192
#: Rows per chunk of ``sequence/*`` arrays.
SEQUENCE_CHUNK = 1 << 16

# Plausibility bounds of stored values, checked by ``mob-builder validate`` on every frame
# (``validate.frame_problems``) and on every window. Checksums catch damaged bytes; these catch
# values that decode cleanly but cannot be motion (stores written without checksums, a bad
# writer, an edit by hand). Each is loose enough that no motion ingest accepts fails it.

#: Largest |trans| component, metres: the same limit at which ingest refuses a source as
#: "wrong units (mm?)" (``MotionSequence.validate``), so validate never rejects what ingest kept.
MAX_TRANS_M = 1e4
#: Largest distance of a posed body joint from its frame's root translation, metres. A body
#: spans about 2 m and the root translation sits within about 1 m of the pelvis (measured
#: at most 1.3 m on the demo and real AMASS sequences).
MAX_JOINT_FROM_TRANS_M = 4.0
#: Largest axis-angle norm in ``frame/poses``, radians. Resampled poses are at most pi; sources
#: at 30 FPS are stored as read, and two full turns leave room for any unwrapped exporter.
MAX_AXIS_ANGLE_RAD = 4 * math.pi
#: Tolerance on the unit norm (and orthogonality) of the two columns of each 6D rotation in
#: ``windows/{x,h,y}``; float32 rounding is about 1e-7.
ROTATION_6D_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Column:
    """One array of the schema: name, numpy dtype, trailing shape, dimension names, meaning."""

    name: str
    dtype: str
    tail: tuple[int, ...]
    dims: tuple[str, ...]
    units: str
    doc: str


SEQUENCE_COLUMNS: tuple[Column, ...] = (
    Column("sequence_id", "str", (), ("sequence",), "", "unique id: '<corpus>/<source_path>#<person>', '@<first frame slot>' appended to each run of a capture split at a long gap, '~mirror' to mirrored copies"),
    Column("corpus", "str", (), ("sequence",), "", "corpus name, e.g. 'amass'"),
    Column("source_path", "str", (), ("sequence",), "", "source file, relative to the corpus root"),
    Column("source_sha256", "str", (), ("sequence",), "", "sha256 of the source file's bytes"),
    Column("person", "int32", (), ("sequence",), "", "person index within a multi-person source"),
    Column("capture", "str", (), ("sequence",), "", "capture id: sequences of one capture share a split"),
    Column("body_model", "str", (), ("sequence",), "", "body model that posed the sequence"),
    Column("family", "str", (), ("sequence",), "", "body-model family of the source: smpl, smplh or smplx"),
    Column("gender", "str", (), ("sequence",), "", "male, female or neutral"),
    Column("fps", "float32", (), ("sequence",), "Hz", f"frame rate of the stored frames ({TARGET_FPS:g})"),
    Column("source_fps", "float64", (), ("sequence",), "Hz", "frame rate of the source file"),
    Column("frame_offset", "int64", (), ("sequence",), "frames", "first row of this sequence in frame/*"),
    Column("frame_count", "int64", (), ("sequence",), "frames", "number of rows of this sequence in frame/*"),
    Column("occ_offset", "int64", (), ("sequence",), "bytes", "first byte of this volume in occupancy/bits"),
    Column("occ_nbytes", "int64", (), ("sequence",), "bytes", "packed size: ceil(X*Y*Z / 8)"),
    Column("occ_shape", "int32", (3,), ("sequence", "axis"), "voxels", "volume shape (X, Y, Z)"),
    Column("occ_origin", "float64", (3,), ("sequence", "axis"), "m", "world position of voxel (0,0,0)'s min corner"),
    Column("occ_unit", "float64", (), ("sequence",), "m", "voxel edge length"),
    Column("num_betas", "int32", (), ("sequence",), "", "how many entries of betas are real"),
    Column("betas", "float32", (-1,), ("sequence", "beta"), "", "source shape coefficients, zero-padded"),
    Column("floor_shift", "float32", (), ("sequence",), "m", "z added to the source translation to put the lowest vertex on z = 0"),
    Column("foot_rest_height", "float32", (4,), ("sequence", "foot_joint"), "m",
           "rest height above the sole of the left/right ankle and foot joints of the posing body (zero of foot contacts)"),
    Column("mirrored", "bool", (), ("sequence",), "", "True for a mirror-augmented copy"),
    Column("mirror_of", "str", (), ("sequence",), "", "sequence_id of the original of a mirrored copy ('' otherwise)"),
    Column("split", "str", (), ("sequence",), "", "'train' or 'test'"),
)

FRAME_COLUMNS: tuple[Column, ...] = (
    Column("poses", "float32", (52, 3), ("frame", "joint", "xyz"), "rad",
           "axis-angle, parent-local: root, 21 body joints, 15 left-hand, 15 right-hand (SMPL-H layout)"),
    Column("trans", "float32", (3,), ("frame", "xyz"), "m", "root translation, world z-up, floor at z = 0"),
    Column("joints", "float32", (22, 3), ("frame", "joint", "xyz"), "m", "posed SMPL body joints, world z-up"),
)

SEQUENCE_NAMES = tuple(c.name for c in SEQUENCE_COLUMNS)
#: The text columns (dtype ``str``): how they are stored depends on the shard's schema version.
TEXT_NAMES = tuple(c.name for c in SEQUENCE_COLUMNS if c.dtype == "str")


def stored_name(column: str, version: int) -> str:
    """Array name of sequence column ``column`` in a shard of schema ``version``: text columns of
    v2 carry :data:`TEXT_SUFFIX`, everything else is stored under its own name."""
    return column + TEXT_SUFFIX if version >= 2 and column in TEXT_NAMES else column


def shard_arrays(version: int) -> tuple[str, ...]:
    """Paths (relative to the shard group) of every array of a shard's motion part."""
    return (tuple(f"{SEQUENCE_GROUP}/{stored_name(c.name, version)}" for c in SEQUENCE_COLUMNS)
            + tuple(f"{FRAME_GROUP}/{c.name}" for c in FRAME_COLUMNS) + (f"{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}",))


def shard_version(shard_attrs: dict) -> int:
    """Schema version of a shard, from its group attributes (``mob_shard.schema_version``; shards
    written before v2 record none and are v1)."""
    return int((shard_attrs.get(ATTR_SHARD) or {}).get("schema_version", 1))

#: The three feature vectors of a window (widths: :mod:`mob_builder.canonical.features`).
FEATURES = ("x", "h", "y")


@functools.cache
def window_columns() -> tuple[Column, ...]:
    """The per-window arrays of ``windows/``, leading dimension W; widths computed from the feature
    layouts and the canonical grid. A function, not a constant, so that importing the schema (every
    reader and writer does) does not import torch with :mod:`mob_builder.canonical`."""
    from mob_builder.canonical.features import FRAME_WIDTH, HISTORY_LAYOUT, STATE_LAYOUT, TARGET_LAYOUT
    from mob_builder.canonical.occupancy import CELLS, PACKED_BYTES

    feature = ("window", "feature")
    return (
        Column("x", "float32", (STATE_LAYOUT.width,), feature, "", "pose state in the canonical frame of the step"),
        Column("h", "float32", (HISTORY_LAYOUT.width,), feature, "", "history"),
        Column("y", "float32", (TARGET_LAYOUT.width,), feature, "", "prediction target"),
        Column("goal_world", "float32", (len(GOAL_JOINTS), 3), ("window", "goal_joint", "xyz"), "m",
               "world positions of root, wrists, feet"),
        Column("frame", "float32", (FRAME_WIDTH,), ("window", "frame_param"), "m, rad",
               "canonical frame: origin x, origin y (m), heading (rad), root height (m)"),
        Column("occupancy", "uint8", (PACKED_BYTES,), ("window", "byte"), "bits",
               f"canonical occupancy, {CELLS}^3 bits packed (numpy.packbits)"),
        Column("sequence", "int32", (), ("window",), "", "row of the sequence in sequence/*"),
        Column("frame_index", "int32", (), ("window",), "frames",
               f"{TARGET_FPS:g} FPS frame of the step within its sequence"),
        Column("phase", "int8", (), ("window",), "frames", "10 FPS phase offset 0, 1 or 2"),
        Column("step", "int32", (), ("window",), "steps", "step number within its run"),
        Column("mirrored", "bool", (), ("window",), "", "copied from the sequence"),
        Column("split", "uint8", (), ("window",), "", "0 train, 1 test"),
    )


#: The per-run arrays of ``windows/``, leading dimension R.
RUN_COLUMNS: tuple[Column, ...] = (
    Column("run_sequence", "int32", (), ("run",), "", "sequence row of each run"),
    Column("run_phase", "int8", (), ("run",), "frames", "phase of each run"),
    Column("run_offset", "int64", (), ("run",), "windows", "first window of each run"),
    Column("run_length", "int64", (), ("run",), "windows", "windows in each run"),
)


@functools.cache
def stats_columns(root: bool = False) -> tuple[Column, ...]:
    """Statistics arrays, one value per feature: a shard's ``windows/stats/`` (``root`` False: sums
    and sums of squares over its train windows, float64) or the store's ``stats/`` (``root``: mean
    and standard deviation over every train window, float32)."""
    widths = {c.name: c.tail[0] for c in window_columns() if c.name in FEATURES}
    kinds = (("mean", "mean"), ("std", "standard deviation")) if root else (("sum", "sum"), ("sumsq", "sum of squares"))
    where = "every train window of the store" if root else "the shard's train windows"
    return tuple(Column(f"{k}_{suffix}", "float32" if root else "float64", (widths[k],), ("feature",), "",
                        f"{what} of {k} over {where}") for k in FEATURES for suffix, what in kinds)


def _rows(group: str, columns: tuple[Column, ...], lead: str | None) -> list[str]:
    """Table rows of ``columns`` under ``group`` as schema v2 stores them; ``lead`` names the
    leading dimension (None: the shape is the tail alone)."""
    rows = []
    for c in columns:
        dims = ([lead] if lead else []) + ["B" if t == -1 else str(t) for t in c.tail]
        dtype, doc = c.dtype, c.doc
        if c.dtype == "str":
            dims, dtype, doc = dims + ["L"], "uint8", f"{doc} (UTF-8, zero-padded)"
        name = stored_name(c.name, SCHEMA_VERSION) if group == SEQUENCE_GROUP else c.name
        rows.append(f"| `{group}/{name}` | {dtype} | [{', '.join(dims)}] | {c.units} | {doc} |")
    return rows


def schema_table() -> str:
    """The arrays of a shard in schema v2 as a Markdown table (pasted into the README)."""
    rows = ["| array | dtype | shape | units | meaning |", "|---|---|---|---|---|"]
    rows += _rows(SEQUENCE_GROUP, SEQUENCE_COLUMNS, "S") + _rows(FRAME_GROUP, FRAME_COLUMNS, "N")
    rows.append(f"| `{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}` | uint8 | [M] | bits | scene volumes, np.packbits of the C-order bool volume, concatenated |")
    return "\n".join(rows)


def windows_table() -> str:
    """The arrays of the windows part (a shard's ``windows/`` and the root ``stats/``) as a
    Markdown table (pasted into the README)."""
    rows = ["| array | dtype | shape | units | meaning |", "|---|---|---|---|---|"]
    rows += _rows(WINDOWS_GROUP, window_columns(), "W") + _rows(WINDOWS_GROUP, RUN_COLUMNS, "R")
    rows += _rows(f"{WINDOWS_GROUP}/{STATS_GROUP}", stats_columns(), None)
    rows += _rows(STATS_GROUP, stats_columns(root=True), None)
    return "\n".join(rows)
