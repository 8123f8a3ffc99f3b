"""Binary ``frame`` messages: the same poses as the JSON ``frame``, as little-endian arrays.

A realtime session that says ``hello {..., "frames": "binary"}`` receives each tick's frame as
one binary WebSocket message instead of JSON text (every other message stays JSON). Writing
JSON is float formatting: 9-15 µs an agent on a 2-core Zen 3, at 10,000 agents 89 ms a tick in
sessions of 64 (156 in sessions of 4), most of the tick; these bytes take 0.3 µs an agent in
sessions of 64 (2.9 in sessions of 4: 28x and 5x, ``bench/fanout.py``). Layout
(:func:`encode_binary_frame`, :func:`decode_binary_frame`), ``n`` agents, offsets in bytes,
every array C order::

    0   magic      4 bytes  b"HOIF"
    4   tick       uint32
    8   t          float64  s (the session's clock, as the JSON frame's "t")
    16  n          uint32
    20  (padding)  4 bytes
    24  ids        int64    [n]
        trans      float32  [n, 3]      m (pelvis minus the body's J0)
        joints     float32  [n, 22, 3]  m, world, SMPL body-joint order
        poses      float32  [n, 22, 3]  axis-angle, root global
        goal_distance float32 [n]       m
        penetration   int32   [n]       solid voxels the body holds (live count, at most 2**31 - 1)
        reached    uint8    [n]         0 / 1
        done       uint8    [n]         0 / 1

Units and frames as in :mod:`hoi_controller.serve.protocol` (world z up, metres, 10 Hz); values
are the engine's float32, not rounded to 5 decimals as in JSON.
"""

from __future__ import annotations

import struct

import numpy as np

MAGIC = b"HOIF"
HEADER = struct.Struct("<4sIdI4x")
#: (name, dtype, trailing shape) of the arrays after the header, in order.
FIELDS = (("ids", "<i8", ()), ("trans", "<f4", (3,)), ("joints", "<f4", (22, 3)), ("poses", "<f4", (22, 3)),
          ("goal_distance", "<f4", ()), ("penetration", "<i4", ()), ("reached", "u1", ()), ("done", "u1", ()))
#: Bytes one agent takes after the header.
AGENT_BYTES = sum(np.dtype(d).itemsize * int(np.prod(s, dtype=np.int64)) for _, d, s in FIELDS)


def encode_binary_frame(tick: int, t: float, arrays, rows: np.ndarray) -> bytes:
    """The binary frame of the agents at ``rows`` of one step (``arrays``: a numpy
    :class:`~hoi_controller.trajectory.StepResult`)."""
    parts = [HEADER.pack(MAGIC, int(tick) % 2**32, float(t), len(rows))]  # the tick wraps after 13 years at 10 Hz
    for name, dtype, _ in FIELDS:
        values = getattr(arrays, name)[rows]
        if name == "penetration":  # a count past int32 says as much as 2**31 - 1 does
            values = np.minimum(values, np.iinfo(np.int32).max)
        parts.append(np.ascontiguousarray(values, dtype=dtype).tobytes())
    return b"".join(parts)


def decode_binary_frame(data: bytes) -> dict:
    """A binary frame as ``{"type": "frame", "tick", "t", "ids", "trans", ...}`` with numpy arrays
    (views of ``data``, ``reached`` and ``done`` as bool); ValueError naming the problem if it is
    not one, flags other than 0 and 1 included."""
    if len(data) < HEADER.size:
        raise ValueError(f"binary frame of {len(data)} bytes is shorter than its {HEADER.size}-byte header")
    magic, tick, t, n = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ValueError(f"not a binary frame: starts with {magic!r}, not {MAGIC!r}")
    if len(data) != HEADER.size + n * AGENT_BYTES:
        raise ValueError(f"binary frame of {n} agents needs {HEADER.size + n * AGENT_BYTES} bytes, got {len(data)}")
    out: dict = {"type": "frame", "tick": tick, "t": t}
    offset = HEADER.size
    for name, dtype, shape in FIELDS:
        count = n * int(np.prod(shape, dtype=np.int64))
        out[name] = np.frombuffer(data, dtype=dtype, count=count, offset=offset).reshape((n, *shape))
        offset += count * np.dtype(dtype).itemsize
    for name in ("reached", "done"):
        if (out[name] > 1).any():
            raise ValueError(f"binary frame: {name} holds {int(out[name].max())}, not 0 or 1")
        out[name] = out[name].astype(bool)
    return out
