"""No code runs from a corpus file: every pickle-reading path refuses globals outside an exact list.

Three payloads, each writing a marker file if it ran: ``numpy.testing._private.utils`` + the
dotted name ``os.system`` (protocol 4's STACK_GLOBAL resolves it through ``utils.os``),
``numpy.testing._private.utils.runstring`` (calls ``exec``) and plain ``posix.system``. They are
fed through ``load_pickle`` and through each adapter's real read path (pickles, joblib, object
arrays in npz and npy); the read must fail naming the global, and the marker must not exist.
Real numpy 1.x and 2.x pickles of every dtype still load.
"""

from __future__ import annotations

import io
import pickle
import struct
import subprocess
import sys
import tracemalloc
import warnings
import zipfile
import zlib
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

from mob_builder.corpora import get_corpus, readers
from mob_builder.corpora.readers import load_joblib, load_pickle
from mob_builder.errors import SourceError
from pipeline.ingest import ingest
from tests.corpus_fixtures import fixtures as fixture_modules
from tests.numpy1_pickles import numpy1_pickle, sample_objects

MODULES = fixture_modules()
CODE = Path(readers.__file__).resolve().parents[2]  # the checkout whose mob_builder is under test

# --- payloads -----------------------------------------------------------------------------------


def _text(value: str) -> bytes:
    data = value.encode()
    return b"X" + struct.pack("<I", len(data)) + data  # BINUNICODE


def _call(module: str, name: str, *args: object, opcode: str = "stack") -> bytes:
    """Opcodes pushing ``module.name(*args)`` (str and empty-dict arguments)."""
    if opcode == "stack":
        head = _text(module) + _text(name) + pickle.STACK_GLOBAL
    else:
        head = pickle.GLOBAL + f"{module}\n{name}\n".encode()
    body = b"".join(_text(a) if isinstance(a, str) else pickle.EMPTY_DICT for a in args)
    return head + pickle.MARK + body + pickle.TUPLE + pickle.REDUCE


PAYLOADS = {
    "dotted_os_system": ("numpy.testing._private.utils.os.system",
                         lambda marker: ("numpy.testing._private.utils", "os.system", f"echo ran > '{marker}'")),
    "runstring": ("numpy.testing._private.utils.runstring",
                  lambda marker: ("numpy.testing._private.utils", "runstring",
                                  f"open({str(marker)!r}, 'w').write('ran')", {})),
    "posix_system": ("posix.system", lambda marker: ("posix", "system", f"echo ran > '{marker}'")),
}


def payload_pickle(kind: str, marker: Path, key: str = "smpl_poses", opcode: str = "stack") -> bytes:
    """A protocol-4 pickle of ``{key: <payload call>}``: a dict, as the adapters expect."""
    _, spec = PAYLOADS[kind]
    return (pickle.PROTO + b"\x04" + pickle.EMPTY_DICT + _text(key) + _call(*spec(marker), opcode=opcode)
            + pickle.SETITEM + pickle.STOP)


def object_npy(payload: bytes) -> bytes:
    """An npy file of a 0-d object array whose pickle is ``payload`` (what np.save writes for a dict)."""
    handle = io.BytesIO()
    np.lib.format.write_array_header_1_0(handle, {"descr": "|O", "fortran_order": False, "shape": ()})
    return handle.getvalue() + payload


def replace_member(npz: Path, member: str, data: bytes) -> None:
    with zipfile.ZipFile(npz) as archive:
        items = [(info.filename, archive.read(info)) for info in archive.infolist()]
    assert member in [name for name, _ in items], member
    with zipfile.ZipFile(npz, "w") as archive:
        for name, raw in items:
            archive.writestr(name, data if name == member else raw)


def write_fixture(corpus: str, root: Path) -> list[Path]:
    module = MODULES[corpus]
    return module.write(root, module.references(np.random.default_rng(0)))


# Each target writes a corpus fixture under ``root``, plants ``payload`` in one file the adapter
# reads, and returns the source to read.

def _first_source(suffix: str):
    def target(corpus: str, root: Path, payload: bytes) -> Path:
        source = next(p for p in write_fixture(corpus, root) if p.name.endswith(suffix))
        source.write_bytes(payload)
        return source
    return target


def _first_frame(pattern: str):
    def target(corpus: str, root: Path, payload: bytes) -> Path:
        folder = write_fixture(corpus, root)[-1]  # a folder of per-frame pickles
        min(folder.glob(pattern)).write_bytes(payload)
        return folder
    return target


def _zlib_joblib(corpus: str, root: Path, payload: bytes) -> Path:
    return _first_source(".pkl")(corpus, root, zlib.compress(payload))


def _npz_member(member: str):
    def target(corpus: str, root: Path, payload: bytes) -> Path:
        source = next(p for p in write_fixture(corpus, root) if p.suffix == ".npz")
        replace_member(source, member, object_npy(payload))
        return source
    return target


def _arctic(corpus: str, root: Path, payload: bytes) -> Path:
    source = write_fixture(corpus, root)[0]
    source.write_bytes(object_npy(payload))
    return source


TARGETS = {
    "aistpp": ("aistpp", _first_source(".pkl")),
    "samp": ("samp", _first_source(".pkl")),
    "proxd": ("proxd", _first_frame("results/*/000.pkl")),
    "egobody": ("egobody", _first_frame("results/frame_*/000.pkl")),
    "behave_frames": ("behave", _first_frame("t*/person/fit02/person_fit.pkl")),
    "gta_human_v1": ("gta_human", _first_source(".pkl")),
    "flag3d_joblib": ("flag3d", _first_source(".pkl")),
    "flag3d_joblib_zlib": ("flag3d", _zlib_joblib),
    "smplx_dict_pkl": ("smplx_dict", _first_source(".pkl")),
    "grab_npz_object_member": ("grab", _npz_member("body.npy")),
    "behave_npz_object_member": ("behave", _npz_member("frame_times.npy")),
    "arctic_npy_object_array": ("arctic", _arctic),
}


@pytest.mark.parametrize("kind", sorted(PAYLOADS))
@pytest.mark.parametrize("opcode", ["stack", "global"])
def test_load_pickle_refuses_each_payload_naming_the_global(kind, opcode, tmp_path):
    marker = tmp_path / "marker"
    path = tmp_path / "evil.pkl"
    path.write_bytes(payload_pickle(kind, marker, opcode=opcode))
    with pytest.raises(SourceError) as info:
        load_pickle(path, expect=dict)
    assert not marker.exists(), "the payload ran"
    assert PAYLOADS[kind][0] in str(info.value) and str(path) in str(info.value), info.value
    assert "refusing to unpickle" in str(info.value)


@pytest.mark.parametrize("kind", sorted(PAYLOADS))
@pytest.mark.parametrize("target", sorted(TARGETS))
def test_every_adapter_read_path_refuses_each_payload(target, kind, tmp_path):
    corpus, plant = TARGETS[target]
    root, marker = tmp_path / corpus, tmp_path / "marker"
    source = plant(corpus, root, payload_pickle(kind, marker))
    adapter = get_corpus(corpus, MODULES[corpus].options)
    with pytest.raises(SourceError) as info:
        adapter.read(source, root)
    assert not marker.exists(), f"{target}: the payload ran"
    assert f"refusing to unpickle {PAYLOADS[kind][0]}" in str(info.value), info.value


def test_a_payload_in_an_npz_member_nobody_reads_never_runs(tmp_path):
    """GRAB's contact/object/hand members are not read at all, so a payload there is inert."""
    root, marker = tmp_path / "grab", tmp_path / "marker"
    source = _npz_member("contact.npy")("grab", root, payload_pickle("runstring", marker))
    (seq,) = get_corpus("grab").read(source, root)
    assert seq.num_frames > 0 and not marker.exists()


def test_the_build_report_shows_the_refusal_and_the_build_goes_on(tmp_path):
    root, marker = tmp_path / "aistpp", tmp_path / "marker"
    sources = write_fixture("aistpp", root)
    sources[0].write_bytes(payload_pickle("dotted_os_system", marker))
    summary = ingest(root, tmp_path / "mob.zarr", corpus="aistpp", workers=0, progress=False, mirror=False)
    assert not marker.exists()
    (failed,) = summary.failed
    assert failed["source_id"] == get_corpus("aistpp").relative(sources[0], root)
    assert "refusing to unpickle numpy.testing._private.utils.os.system" in failed["reason"], failed["reason"]
    assert "expected a pickled dict" not in failed["reason"]
    assert summary.ingested_files == len(sources) - 1


def test_the_allow_list_is_exact_pairs_without_dotted_names():
    allowed = readers.ALLOWED_GLOBALS
    assert allowed, "empty allow-list"
    for module, name in allowed:
        assert "." not in name, (module, name)
        assert module.split(".")[0] in ("numpy", "builtins", "__builtin__", "collections", "_codecs"), module
    assert ("numpy.testing._private.utils", "runstring") not in allowed
    # what the unpickler resolves is exactly the documented list, for plain pickles and joblib files
    for joblib in (False, True):
        assert set(readers.SafeUnpickler(io.BytesIO(b""), joblib=joblib)._globals) == allowed


# --- what a corpus pickle may hold still loads ----------------------------------------------------


def assert_same(got, want, where="value"):
    assert type(got) is type(want), f"{where}: {type(got).__name__} != {type(want).__name__}"
    if isinstance(want, np.ndarray):
        assert got.dtype == want.dtype and got.dtype.str == want.dtype.str, f"{where}: {got.dtype} != {want.dtype}"
        assert got.shape == want.shape and got.flags.f_contiguous == want.flags.f_contiguous, where
        if want.dtype == object:
            for k, (a, b) in enumerate(zip(got.reshape(-1), want.reshape(-1))):
                assert_same(a, b, f"{where}[{k}]")
        else:
            np.testing.assert_array_equal(got, want, err_msg=where)
    elif isinstance(want, np.dtype):
        assert got == want and got.str == want.str, f"{where}: {got} != {want}"
    elif isinstance(want, (dict, OrderedDict)):
        assert list(got) == list(want), where
        for key in want:
            assert_same(got[key], want[key], f"{where}[{key!r}]")
    elif isinstance(want, (list, tuple)):
        assert len(got) == len(want), where
        for k, (a, b) in enumerate(zip(got, want)):
            assert_same(a, b, f"{where}[{k}]")
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


def plain_loads(data: bytes) -> object:
    """What the unrestricted unpickler makes of ``data`` (numpy's own reconstruction: it turns
    non-native byte orders native below protocol 5, so this is the reference, not the source)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return pickle.loads(data, encoding="latin1")


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_numpy_arrays_dtypes_scalars_and_containers_load(protocol, tmp_path):
    path = tmp_path / "ok.pkl"
    path.write_bytes(pickle.dumps(sample_objects(), protocol=protocol))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert_same(load_pickle(path, expect=dict), plain_loads(path.read_bytes()))


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_pickles_written_by_numpy_1_load_without_warnings(protocol, tmp_path):
    data = numpy1_pickle(protocol)
    assert b"numpy.core.multiarray" in data  # numpy 1.x module names
    path = tmp_path / "numpy1.pkl"
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy 2 warns on imports of numpy.core.*
        got = load_pickle(path, expect=dict)
    assert_same(got, plain_loads(data))
    assert_same(got["f8"], sample_objects()["f8"])


def test_the_real_trumans_pickle_loads_as_the_plain_unpickler_reads_it(shared):
    path = shared / "data/motion/smplx/trumans_sitting_yup.pkl"
    with open(path, "rb") as handle:
        want = pickle.load(handle, encoding="latin1")
    assert_same(load_pickle(path, expect=dict), want)


def test_joblib_reads_the_same_values(tmp_path):
    from tests.corpus_fixtures.flag3d import joblib_dump

    value = {"poses": np.arange(12, dtype=np.float32).reshape(4, 3), "shapes": np.zeros((1, 10)), "n": 3}
    for protocol in (2, 4):
        path = joblib_dump(value, tmp_path / f"p{protocol}.pkl", protocol=protocol)
        assert_same(load_joblib(path), value)
        path.write_bytes(zlib.compress(path.read_bytes()))
        assert_same(load_joblib(path), value)


# --- numpy's own reconstructors are not reached with arguments that break them --------------------


class _Reduce:
    def __init__(self, *reduce):
        self.reduce = reduce

    def __reduce__(self):
        return self.reduce


def test_an_object_array_shorter_than_its_shape_is_refused_not_a_crash(tmp_path):
    """numpy's ndarray.__setstate__ reads past a too-short object list (garbage pointers, SIGSEGV)."""
    from numpy._core.multiarray import _reconstruct

    path = tmp_path / "short.pkl"
    evil = _Reduce(_reconstruct, (np.ndarray, (0,), b"b"), (1, (100000,), np.dtype(object), False, [1]))
    path.write_bytes(pickle.dumps({"poses": evil}, protocol=2))
    code = ("import sys; from mob_builder.corpora.readers import load_pickle\n"
            "from mob_builder.errors import SourceError\n"
            f"try:\n    load_pickle({str(path)!r})\nexcept SourceError as exc:\n    print('refused:', exc)\n")
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(CODE), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, f"exit {done.returncode}: {done.stderr[-500:]}"
    assert "refused:" in done.stdout and "100000 items" in done.stdout, done.stdout


@pytest.mark.parametrize("call, reason", [
    ((bytes, (256 << 20,)), "refusing to unpickle bytes(int)"),
    ((bytearray, (256 << 20,)), "refusing to unpickle bytearray(int)"),
])
def test_a_few_bytes_of_pickle_cannot_allocate_gigabytes(call, reason, tmp_path):
    path = tmp_path / "alloc.pkl"
    path.write_bytes(pickle.dumps({"x": _Reduce(*call)}, protocol=2))
    tracemalloc.start()
    try:
        with pytest.raises(SourceError, match=reason.replace("(", r"\(").replace(")", r"\)")):
            load_pickle(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, f"peak {peak:,} bytes"


def test_numpy_reconstructors_called_otherwise_than_numpy_does_are_refused(tmp_path):
    from numpy._core.multiarray import _reconstruct, scalar

    cases = {
        "direct ndarray call": _Reduce(np.ndarray, ((1 << 20,),)),
        "_reconstruct of a big shape": _Reduce(_reconstruct, (np.ndarray, (1 << 30,), b"b")),
        "object array from bytes": _Reduce(_reconstruct, (np.ndarray, (0,), b"b"),
                                           (1, (2,), np.dtype(object), False, b"\x41" * 16)),
        "scalar of the wrong size": _Reduce(scalar, (np.dtype("f8"), b"\x00")),
    }
    for value in cases.values():
        path = tmp_path / "case.pkl"
        path.write_bytes(pickle.dumps({"x": value}, protocol=2))
        with pytest.raises(SourceError, match="cannot read file"):
            load_pickle(path)
