"""MOB store schema, version 1: the public contract of every store we write.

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

This module is the single description of those arrays: the writer, the validator and the
README table are all generated from :data:`SEQUENCE_COLUMNS` and :data:`FRAME_COLUMNS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mob_builder.conventions import TARGET_FPS

SCHEMA_VERSION = 1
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

#: Frames per chunk of ``frame/*`` arrays (a 4096-frame chunk of poses is 2.5 MB raw).
FRAME_CHUNK = 4096
#: Bytes per chunk of ``occupancy/bits``.
BITS_CHUNK = 1 << 20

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
    Column("sequence_id", "str", (), ("sequence",), "", "unique id: '<corpus>/<source_path>#<person>', '~mirror' appended for mirrored copies"),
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


def schema_table() -> str:
    """The arrays of schema v1 as a Markdown table (pasted into the README)."""
    rows = ["| array | dtype | shape | units | meaning |", "|---|---|---|---|---|"]
    for group, columns, lead in ((SEQUENCE_GROUP, SEQUENCE_COLUMNS, "S"), (FRAME_GROUP, FRAME_COLUMNS, "N")):
        for c in columns:
            tail = ", ".join("B" if t == -1 else str(t) for t in c.tail)
            shape = f"[{lead}{', ' + tail if tail else ''}]"
            rows.append(f"| `{group}/{c.name}` | {c.dtype} | {shape} | {c.units} | {c.doc} |")
    rows.append(f"| `{OCCUPANCY_GROUP}/{OCCUPANCY_BITS}` | uint8 | [M] | bits | scene volumes, np.packbits of the C-order bool volume, concatenated |")
    return "\n".join(rows)
