"""Safe readers for the file formats corpora ship: npz, npy, pickle, joblib, JSON transforms.

Corpus files are untrusted input, and unpickling runs code. Every pickle read here goes through
:class:`SafeUnpickler`: a global is resolved only if its exact ``(module, name)`` pair is in
:data:`ALLOWED_GLOBALS` (the few numpy reconstructors a pickled array, dtype or scalar needs, and
builtin containers), and every reconstructor checks its arguments before numpy sees them (numpy's
own ``ndarray.__setstate__`` reads out of bounds for an object array whose list is shorter than
its shape). Anything else is refused with an error naming ``module.name``.

Sizes are checked before memory is spent: an npz is read member by member, only the members an
adapter asks for (:func:`read_npz`), each after its uncompressed size (``ZipInfo.file_size``) is
checked against :data:`MAX_MEMBER_BYTES` and :data:`MAX_FILE_BYTES` and against what its npy header
declares. Low-level failures (truncated zips, bad pickles, wrong JSON) become
:class:`~mob_builder.errors.SourceError` naming the file, through
:func:`~mob_builder.corpora.base.guarded_read`.
"""

from __future__ import annotations

import bz2
import collections
import io
import json
import lzma
import math
import pickle
import zipfile
import zlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from mob_builder.corpora.base import guarded_read
from mob_builder.errors import SourceError

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

ZIP_MAGIC = b"PK\x03\x04"

#: Largest uncompressed npz member (or npy file) read for one key, in bytes. A member over it is
#: refused before it is decompressed. Module-level so a deployment can raise it.
MAX_MEMBER_BYTES = 1 << 30
#: Largest number of bytes read from one file: the members of an npz that are read, together, or
#: a pickle / joblib file after decompression.
MAX_FILE_BYTES = 2 << 30

#: Every global a corpus pickle may name, as exact ``(module, name)`` pairs: numpy arrays, dtypes
#: and scalars as numpy 1.x (``numpy.core``) and 2.x (``numpy._core``) pickle them with protocols
#: 2-5, and builtin containers (``__builtin__`` is the Python 2 spelling). No prefixes, no dotted
#: names: ``numpy.testing._private.utils`` + ``os.system`` is refused like ``posix.system``.
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset({
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),  # protocol 5
    ("numpy._core.numeric", "_frombuffer"),
    *((module, name) for module in ("builtins", "__builtin__")
      for name in ("set", "frozenset", "complex", "bytes", "bytearray")),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # bytes in protocol-2 pickles
})
#: What joblib's format adds (FLAG3D): the wrapper that precedes each array's raw bytes.
JOBLIB_GLOBALS: frozenset[tuple[str, str]] = frozenset({
    ("joblib.numpy_pickle", "NumpyArrayWrapper"),
    ("sklearn.externals.joblib.numpy_pickle", "NumpyArrayWrapper"),
})
#: Dtype strings ``numpy.dtype`` is rebuilt from: booleans, numbers, bytes, str, void, object.
_DTYPE_KINDS = frozenset("biufcSUVO")
_MAX_NDIM = 32


def _refuse(what: str) -> pickle.UnpicklingError:
    return pickle.UnpicklingError(f"refusing to unpickle {what} (only numpy arrays, dtypes, scalars and builtins)")


class _Ndarray:
    """What the global ``numpy.ndarray`` resolves to: a name ``_reconstruct`` accepts, not a callable."""

    def __repr__(self) -> str:
        return "numpy.ndarray"

    def __call__(self, *args, **kwargs):
        raise _refuse("a direct call of numpy.ndarray")


_NDARRAY = _Ndarray()


def _shape(value: object, what: str) -> tuple[int, ...]:
    if not isinstance(value, tuple) or len(value) > _MAX_NDIM:
        raise pickle.UnpicklingError(f"{what}: shape must be a tuple of at most {_MAX_NDIM} sizes, got {value!r:.80}")
    out = []
    for n in value:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise pickle.UnpicklingError(f"{what}: shape holds {n!r}, not a size")
        out.append(int(n))
    return tuple(out)


def _raw(data: object, what: str) -> bytes | bytearray:
    if isinstance(data, str):  # a Python 2 str, read as latin1
        return data.encode("latin1")
    if isinstance(data, (bytes, bytearray)):
        return data
    raise pickle.UnpicklingError(f"{what}: data must be bytes, got {type(data).__name__}")


def _plain_dtype(dtype: object, what: str, objects: bool = False) -> np.dtype:
    """``dtype`` if it is a numpy dtype without Python objects (or, with ``objects``, plain ``O``)."""
    if not isinstance(dtype, np.dtype):
        raise pickle.UnpicklingError(f"{what}: expected a numpy dtype, got {type(dtype).__name__}")
    if dtype.hasobject and not (objects and dtype.kind == "O" and dtype.fields is None and dtype.shape == ()):
        raise pickle.UnpicklingError(f"{what}: dtype {dtype} mixes Python objects into a structured or sub-array "
                                     "dtype (refusing to unpickle it)")
    return dtype


class SafeUnpickler(pickle._Unpickler):  # the pure-Python unpickler: its BUILD and NEWOBJ are overridable
    """A pickle reader that builds numpy arrays, dtypes, scalars and builtin containers only.

    Python 2 pickles are read with ``encoding="latin1"`` (numpy's convention). ``joblib``: also
    accept joblib's ``NumpyArrayWrapper`` and read the raw array bytes that follow it (FLAG3D).
    """

    dispatch = pickle._Unpickler.dispatch.copy()

    def __init__(self, handle, encoding: str = "latin1", joblib: bool = False) -> None:
        super().__init__(handle, encoding=encoding)
        self._handle = handle
        self._joblib = joblib
        self._pending: dict[int, object] = {}  # arrays and dtypes made here that await their one BUILD
        self._globals = {
            ("numpy", "ndarray"): _NDARRAY,
            ("numpy", "dtype"): self._dtype,
            **{(module, "_reconstruct"): self._reconstruct for module in ("numpy.core.multiarray",
                                                                           "numpy._core.multiarray")},
            **{(module, "scalar"): _scalar for module in ("numpy.core.multiarray", "numpy._core.multiarray")},
            **{(module, "_frombuffer"): _frombuffer for module in ("numpy.core.numeric", "numpy._core.numeric")},
            **{(module, name): value for module in ("builtins", "__builtin__")
               for name, value in (("set", set), ("frozenset", frozenset), ("complex", complex),
                                   ("bytes", _bytes), ("bytearray", _bytearray))},
            ("collections", "OrderedDict"): collections.OrderedDict,
            ("_codecs", "encode"): _encode,
        }  # keys: exactly ALLOWED_GLOBALS (tests/test_safe_readers.py checks that they agree)

    def find_class(self, module: str, name: str):
        key = (module, name)
        if self._joblib and key in JOBLIB_GLOBALS:
            return _ArrayWrapper
        if self._joblib and name == "NDArrayWrapper":
            raise pickle.UnpicklingError("joblib < 0.10 format (arrays in side files) is not supported")
        if key in self._globals:
            return self._globals[key]
        raise _refuse(f"{module}.{name}")

    # --- numpy reconstructors, each checking its arguments -------------------------------------

    def _reconstruct(self, subtype: object, shape: object, code: object) -> np.ndarray:
        """``ndarray.__reduce__``'s ``_reconstruct(ndarray, (0,), b'b')``: an empty array for BUILD."""
        if subtype is not _NDARRAY or _shape(shape, "_reconstruct") != (0,) or code not in (b"b", "b"):
            raise _refuse(f"_reconstruct({subtype!r}, {shape!r}, {code!r}) (numpy writes (ndarray, (0,), b'b'))")
        array = np.empty(0, dtype=np.int8)
        self._pending[id(array)] = array
        return array

    def _dtype(self, spec: object, align: object = False, copy: object = True) -> np.dtype:
        """``dtype.__reduce__``'s ``dtype('f8', False, True)``; always a copy, so that BUILD can never
        alter one of numpy's shared builtin dtypes."""
        if not (isinstance(spec, str) and 0 < len(spec) <= 12 and spec[0] in _DTYPE_KINDS
                and (spec[1:] == "" or (spec[1:].isascii() and spec[1:].isdigit()))):
            raise _refuse(f"numpy.dtype({spec!r})")
        dtype = np.dtype(spec, bool(align), True)
        self._pending[id(dtype)] = dtype
        return dtype

    def _build_array(self, array: np.ndarray, state: object) -> None:
        if not isinstance(state, tuple) or len(state) not in (4, 5) or (len(state) == 5 and state[0] != 1):
            raise pickle.UnpicklingError("array state must be (1, shape, dtype, fortran, data)")
        shape, dtype, fortran, data = state[-4:]
        shape = _shape(shape, "array")
        dtype = _plain_dtype(dtype, "array", objects=True)
        count = math.prod(shape)
        if dtype.hasobject:
            if not isinstance(data, list) or len(data) != count:
                got = f"{len(data)} items" if isinstance(data, list) else type(data).__name__
                raise pickle.UnpicklingError(f"object array of shape {list(shape)} holds {got}, not {count} items")
        else:
            data = _raw(data, "array")
            if len(data) != count * dtype.itemsize or (dtype.itemsize == 0 and count):
                raise pickle.UnpicklingError(f"array of shape {list(shape)} {dtype} needs {count * dtype.itemsize} "
                                             f"bytes, the pickle holds {len(data)}")
        array.__setstate__((1, shape, dtype, bool(fortran), data))

    def _build_dtype(self, target: np.dtype, state: object) -> None:
        """Rebuild the dtype from its state with numpy's public constructors, then give ``target``
        numpy's own state of that dtype (offsets and sizes checked, no object fields)."""
        if not isinstance(state, tuple) or len(state) != 8 or state[0] != 3:
            raise pickle.UnpicklingError(f"dtype state must be numpy's version-3 tuple, got {state!r:.80}")
        _, order, sub, names, fields, elsize, _, _ = state
        if order not in ("<", ">", "|", "="):
            raise pickle.UnpicklingError(f"dtype byte order {order!r}")
        if sub is None and names is None and fields is None:
            if target.kind in "SUV" and elsize != target.itemsize:
                raise pickle.UnpicklingError(f"dtype {target} with item size {elsize!r}")
            rebuilt = target.newbyteorder(order) if order in "<>" else target
        elif sub is not None and names is None and fields is None and target.kind == "V":
            if not isinstance(sub, tuple) or len(sub) != 2:
                raise pickle.UnpicklingError("sub-array dtype state must be (dtype, shape)")
            rebuilt = np.dtype((_plain_dtype(sub[0], "sub-array dtype"), _shape(sub[1], "sub-array dtype")))
        elif sub is None and target.kind == "V" and isinstance(names, tuple) and isinstance(fields, dict) \
                and all(isinstance(n, str) for n in names) and set(names) == set(fields) \
                and len(names) == len(fields) and isinstance(elsize, int):
            formats, offsets = [], []
            for name in names:
                field = fields[name]
                if not isinstance(field, tuple) or len(field) not in (2, 3) \
                        or (len(field) == 3 and field[2] is not None):
                    raise pickle.UnpicklingError(f"dtype field {name!r} must be (dtype, offset)")
                dtype, offset = _plain_dtype(field[0], f"dtype field {name!r}"), field[1]
                if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0 \
                        or offset + dtype.itemsize > elsize:
                    raise pickle.UnpicklingError(f"dtype field {name!r} at offset {offset!r} does not fit in "
                                                 f"{elsize} bytes")
                formats.append(dtype)
                offsets.append(offset)
            rebuilt = np.dtype({"names": list(names), "formats": formats, "offsets": offsets, "itemsize": elsize})
        else:
            raise pickle.UnpicklingError(f"unsupported dtype state for {target}: {state!r:.120}")
        if rebuilt.itemsize != target.itemsize:
            raise pickle.UnpicklingError(f"dtype state of {rebuilt.itemsize} bytes for a {target.itemsize}-byte dtype")
        target.__setstate__(rebuilt.__reduce__()[2])

    def load_build(self) -> None:
        state = self.stack.pop()
        inst = self.stack[-1]
        if isinstance(inst, _ArrayWrapper):
            inst.set_state(state)
            self.stack[-1] = inst.read(self._handle)
            return
        if self._pending.pop(id(inst), None) is not inst:
            raise _refuse(f"the state of a {type(inst).__name__} object (BUILD)")
        if isinstance(inst, np.ndarray):
            self._build_array(inst, state)
        else:
            self._build_dtype(inst, state)

    def load_newobj(self) -> None:
        args = self.stack.pop()
        cls = self.stack.pop()
        if cls is not _ArrayWrapper or args:
            raise _refuse(f"{getattr(cls, '__name__', cls)!r} via NEWOBJ")
        self.append(_ArrayWrapper())

    def _refused_opcode(self) -> None:
        raise pickle.UnpicklingError("refusing to unpickle an INST, OBJ, NEWOBJ_EX or EXT opcode "
                                     "(numpy arrays and builtins do not use them)")

    dispatch[pickle.BUILD[0]] = load_build
    dispatch[pickle.NEWOBJ[0]] = load_newobj
    for _opcode in (pickle.INST, pickle.OBJ, pickle.NEWOBJ_EX, pickle.EXT1, pickle.EXT2, pickle.EXT4):
        dispatch[_opcode[0]] = _refused_opcode
    del _opcode


def _scalar(dtype: object, data: object) -> object:
    """``numpy.core.multiarray.scalar(dtype, bytes)``: a numpy scalar from exactly one item's bytes."""
    dtype = _plain_dtype(dtype, "scalar", objects=True)
    if dtype.hasobject:
        return data  # numpy pickles an object scalar as the object itself
    data = _raw(data, "scalar")
    if len(data) != dtype.itemsize:
        raise pickle.UnpicklingError(f"scalar of dtype {dtype} needs {dtype.itemsize} bytes, got {len(data)}")
    return _multiarray.scalar(dtype, bytes(data))


def _frombuffer(buffer: object, dtype: object, shape: object, order: object) -> np.ndarray:
    """Protocol 5's ``_frombuffer(buffer, dtype, shape, order)``, with the sizes checked."""
    dtype = _plain_dtype(dtype, "_frombuffer")
    shape = _shape(shape, "_frombuffer")
    data = _raw(buffer, "_frombuffer")
    if order not in ("C", "F") or len(data) != math.prod(shape) * dtype.itemsize or dtype.itemsize == 0:
        raise pickle.UnpicklingError(f"_frombuffer of {len(data)} bytes as {list(shape)} {dtype} order {order!r}")
    return _numeric._frombuffer(data, dtype, shape, order)


def _encode(text: object, encoding: object = "latin1") -> bytes:
    """``_codecs.encode(str, 'latin1')``: how protocol 2 writes bytes."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise _refuse(f"_codecs.encode of {type(text).__name__} as {encoding!r}")
    return text.encode("latin1")


def _bytes_args(args: tuple, what: str) -> tuple:
    # bytes(n) / bytearray(n) would allocate n bytes from a few bytes of pickle: only copies are allowed
    if len(args) > 2 or (args and not isinstance(args[0], (str, bytes, bytearray))) \
            or (args and isinstance(args[0], str) and args[1:] not in (("latin1",), ("latin-1",))):
        raise _refuse(f"{what}({', '.join(type(a).__name__ for a in args)})")
    return args


def _bytes(*args: object) -> bytes:
    return bytes(*_bytes_args(args, "bytes"))


def _bytearray(*args: object) -> bytearray:
    return bytearray(*_bytes_args(args, "bytearray"))


def _check_file_size(path: Path, size: int, limit: int | None, what: str = "file") -> None:
    limit = MAX_FILE_BYTES if limit is None else limit
    if size > limit:
        raise SourceError(path, f"{what} is {size:,} bytes, over the limit of {limit:,} bytes per file")


def load_pickle(path: Path, expect: type | None = None, *, max_bytes: int | None = None) -> object:
    """A pickle of numpy arrays and builtins; ``expect=dict`` also checks the top-level type.

    ``max_bytes``: largest file accepted (default :data:`MAX_FILE_BYTES`).
    """

    def load() -> object:
        _check_file_size(path, Path(path).stat().st_size, max_bytes)
        with open(path, "rb") as handle:
            return SafeUnpickler(handle).load()

    data = guarded_read(path, load)
    if expect is not None and not isinstance(data, expect):
        raise SourceError(path, f"expected a pickled {expect.__name__}, got {type(data).__name__}")
    return data


# --- npy / npz ----------------------------------------------------------------------------------


class NpzArrays(dict):
    """The arrays read from an npz, by key; ``members`` lists every key the file holds (read or not),
    for messages such as "missing key 'x' (keys present: ...)"."""

    def __init__(self, members: Iterable[str]) -> None:
        super().__init__()
        self.members = tuple(sorted(members))


def _read_member(stream, size: int, name: str, path: Path, allow_objects: bool) -> np.ndarray:
    """One npy from ``stream`` (a zip member or a file) of ``size`` bytes; the header must declare
    exactly the data that follows, so nothing is allocated for a size the file does not hold."""
    version = np.lib.format.read_magic(stream)
    header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, _, dtype = header(stream)
    if dtype.hasobject:
        if not allow_objects:
            raise SourceError(path, f"array {name!r} holds Python objects, which this format does not use")
        value = SafeUnpickler(stream).load()  # numpy stores an object array as a pickle after the header
        while stream.read(1 << 20):  # to the end (at most ``size``), so that a zip member checks its CRC
            pass
        return value if isinstance(value, np.ndarray) else np.asarray(value)
    data = size - stream.tell()
    count = math.prod(shape)
    if data != count * dtype.itemsize or (dtype.itemsize == 0 and count):
        raise SourceError(path, f"{name}.npy: header says {list(shape)} {dtype} ({count * dtype.itemsize:,} bytes) "
                                f"but the member holds {data:,} bytes of data")
    stream.seek(0)
    array = np.lib.format.read_array(stream, allow_pickle=False)
    if stream.read(1):  # also makes a zip member check its CRC at its end
        raise SourceError(path, f"{name}.npy: data continues past the array its header declares")
    return array


def read_npz(path: Path, required: Iterable[str] = (), optional: Iterable[str] = (), *,
             allow_objects: bool = False, unwrap: bool = False, max_member_bytes: int | None = None,
             max_file_bytes: int | None = None) -> NpzArrays:
    """The arrays ``required`` and ``optional`` of an npz, loaded eagerly (truncation surfaces here).

    Members not named are never decompressed (an object array or a zip bomb in one is no
    error). A missing ``required`` key is a SourceError listing the keys present. Before a member
    is read, its uncompressed size must be at most ``max_member_bytes`` (default
    :data:`MAX_MEMBER_BYTES`) and the members read together at most ``max_file_bytes`` (default
    :data:`MAX_FILE_BYTES`), and its npy header must declare exactly the bytes it holds.

    ``allow_objects``: accept object arrays in the keys read (GRAB's dicts, BEHAVE's frame_times),
    unpickled with :class:`SafeUnpickler`; ``unwrap``: replace 0-d arrays by their single item
    (GRAB's parse_npz).
    """
    required, optional = tuple(required), tuple(optional)
    if not required and not optional:
        raise TypeError("read_npz: name the keys to read (required and/or optional)")
    member_limit = MAX_MEMBER_BYTES if max_member_bytes is None else max_member_bytes
    file_limit = MAX_FILE_BYTES if max_file_bytes is None else max_file_bytes

    def load() -> NpzArrays:
        with open(path, "rb") as handle:
            magic = handle.read(4)
        if magic != ZIP_MAGIC:
            raise SourceError(path, f"not an npz file (starts with {magic!r}, expected a zip archive)")
        with zipfile.ZipFile(path) as archive:
            infos = {info.filename[:-4]: info for info in archive.infolist() if info.filename.endswith(".npy")}
            out = NpzArrays(infos)
            for key in required:
                if key not in infos:
                    raise SourceError(path, f"missing key {key!r} (keys present: {list(out.members)})")
            wanted = [key for key in dict.fromkeys(required + optional) if key in infos]
            for key in wanted:
                if infos[key].file_size > member_limit:
                    raise SourceError(path, f"member {key}.npy unpacks to {infos[key].file_size:,} bytes, over the "
                                            f"limit of {member_limit:,} bytes per member")
            total = sum(infos[key].file_size for key in wanted)
            if total > file_limit:
                raise SourceError(path, f"members {', '.join(wanted)} unpack to {total:,} bytes, over the limit of "
                                        f"{file_limit:,} bytes per file")
            for key in wanted:
                with archive.open(infos[key]) as stream:
                    array = _read_member(stream, infos[key].file_size, key, path, allow_objects)
                out[key] = array.item() if unwrap and array.shape == () else array
        return out

    return guarded_read(path, load)


def read_npy(path: Path, allow_objects: bool = False, *, max_bytes: int | None = None) -> np.ndarray:
    """One ``.npy`` file (ARCTIC's ``np.save``'d dicts are 0-d object arrays: ``allow_objects``);
    at most ``max_bytes`` (default :data:`MAX_MEMBER_BYTES`), its header matching its size."""
    limit = MAX_MEMBER_BYTES if max_bytes is None else max_bytes

    def load() -> np.ndarray:
        size = Path(path).stat().st_size
        if size > limit:
            raise SourceError(path, f"file is {size:,} bytes, over the limit of {limit:,} bytes per array")
        with open(path, "rb") as handle:
            return _read_member(handle, size, Path(path).name.removesuffix(".npy"), path, allow_objects)

    return guarded_read(path, load)


def read_json(path: Path) -> object:
    return guarded_read(path, lambda: json.loads(Path(path).read_text(encoding="utf-8")))


def read_transform(path: Path, what: str, key: str | None = None) -> np.ndarray:
    """A 4x4 rigid transform from a JSON file (a bare nested list, or ``{key: 4x4}``)."""
    data = read_json(path)
    if key is not None:
        if not isinstance(data, dict) or key not in data:
            raise SourceError(path, f"{what}: expected a JSON object with key {key!r}")
        data = data[key]
    try:
        matrix = np.asarray(data, dtype=np.float64)
    except (TypeError, ValueError):
        raise SourceError(path, f"{what} is not a numeric 4x4 matrix") from None
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise SourceError(path, f"{what} must be a finite 4x4 matrix, got shape {list(matrix.shape)}")
    return matrix


# --- joblib (FLAG3D): a pickle stream where each array is a wrapper followed by raw bytes -------

_WRAPPER_KEYS = frozenset({"subclass", "shape", "order", "dtype", "allow_mmap", "numpy_array_alignment_bytes"})


class _ArrayWrapper:
    """Stand-in for ``joblib.numpy_pickle.NumpyArrayWrapper``: its state says how to read the
    array bytes that follow it in the stream (joblib 0.10+, ``joblib/numpy_pickle.py``)."""

    def set_state(self, state: object) -> None:
        if not isinstance(state, dict) or not {"shape", "dtype"} <= set(state) <= _WRAPPER_KEYS:
            raise pickle.UnpicklingError("joblib array wrapper state is not joblib's")
        if state.get("subclass", _NDARRAY) is not _NDARRAY:
            raise _refuse(f"a joblib array of subclass {state['subclass']!r}")
        if isinstance(state["dtype"], np.dtype) and state["dtype"].hasobject:
            raise pickle.UnpicklingError("joblib array of Python objects (refusing to unpickle it)")
        self.dtype = _plain_dtype(state["dtype"], "joblib array")
        self.shape = _shape(state["shape"], "joblib array")
        self.order = state.get("order", "C")
        self.aligned = state.get("numpy_array_alignment_bytes") is not None

    def read(self, handle) -> np.ndarray:
        if self.aligned:  # joblib >= 1.2: 1 length byte + padding
            padding = handle.read(1)
            if len(padding) != 1:
                raise EOFError("joblib stream ends before an array's padding byte")
            handle.read(int.from_bytes(padding, "little"))
        count = math.prod(self.shape)
        size = count * self.dtype.itemsize
        data = handle.read(size)
        if len(data) != size:
            raise EOFError(f"joblib stream ends inside an array ({len(data)} of {size} bytes)")
        array = np.frombuffer(data, dtype=self.dtype, count=count).copy()
        if self.order == "F":
            return array.reshape(self.shape[::-1]).transpose()
        return array.reshape(self.shape)


def _decompressed(raw: bytes, path: Path, limit: int) -> bytes:
    """The pickle stream of a joblib file: joblib's compressors are recognised by their magic, and
    decompression stops past ``limit`` bytes (a small compressed file may unpack to gigabytes)."""
    if raw.startswith(b"ZF"):
        raise SourceError(path, "joblib < 0.10 compressed format ('ZF') is not supported")
    if raw.startswith(b"\x04\x22\x4d\x18"):
        raise SourceError(path, "lz4-compressed joblib file: decompress it with the lz4 package first")
    if raw.startswith(b"\x78"):
        decompressor = zlib.decompressobj()
    elif raw.startswith(b"\x1f\x8b"):
        decompressor = zlib.decompressobj(wbits=31)  # gzip
    elif raw.startswith(b"BZh"):
        decompressor = bz2.BZ2Decompressor()
    elif raw.startswith(b"\xfd7zXZ"):
        decompressor = lzma.LZMADecompressor(format=lzma.FORMAT_XZ)
    elif raw.startswith(b"\x5d\x00\x00"):
        decompressor = lzma.LZMADecompressor(format=lzma.FORMAT_ALONE)
    else:
        return raw
    data = decompressor.decompress(raw, limit + 1)
    if len(data) > limit:
        raise SourceError(path, f"compressed joblib file unpacks to more than {limit:,} bytes, the limit per file")
    if not decompressor.eof:
        raise EOFError("compressed joblib stream ends early")
    return data


def load_joblib(path: Path, *, max_bytes: int | None = None) -> object:
    """``joblib.load(path)`` for files of numpy arrays and builtins, without joblib; at most
    ``max_bytes`` (default :data:`MAX_FILE_BYTES`) on disk and after decompression."""
    limit = MAX_FILE_BYTES if max_bytes is None else max_bytes

    def load() -> object:
        _check_file_size(path, Path(path).stat().st_size, limit)
        stream = _decompressed(Path(path).read_bytes(), path, limit)
        return SafeUnpickler(io.BytesIO(stream), joblib=True).load()

    return guarded_read(path, load)
