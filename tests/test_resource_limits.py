"""Resource bombs: memory is spent only on what an adapter reads, within limits checked first.

* an npz member nobody reads is never decompressed (a zip bomb there costs nothing);
* a member that is read is refused by its uncompressed size, or by an npy header that disagrees
  with it, before anything is allocated;
* joblib and pickle files are bounded the same way;
* a sequence longer than ``--max-seconds`` fails, naming its length and the limit, before it
  is resampled or posed; in-process runs show frames posed within a long file.
"""

from __future__ import annotations

import io
import math
import pickle
import subprocess
import sys
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mob_builder.corpora import get_corpus, readers
from mob_builder.errors import SourceError
from mob_builder.manifest import MANIFEST_DIR, load_build_manifest
from mob_builder.motion import MotionSequence
from mob_builder.store.reader import MobStore
from pipeline.cli import app
from pipeline.ingest import ingest
from tests.corpus_fixtures import fixtures as fixture_modules
from tests.factories import amass_npz

CODE = Path(readers.__file__).resolve().parents[2]  # the checkout whose mob_builder is under test
BOMB_BYTES = 300 << 20


def npy_header(shape: tuple[int, ...], dtype: str = "<f8") -> bytes:
    handle = io.BytesIO()
    np.lib.format.write_array_header_1_0(handle, {"descr": dtype, "fortran_order": False, "shape": shape})
    return handle.getvalue()


def add_zero_member(npz: Path, key: str, shape: tuple[int, ...], data_bytes: int | None = None) -> int:
    """Append ``<key>.npy`` of zeros (deflated, streamed: never held in memory) whose header
    declares ``shape`` float64 and which holds ``data_bytes`` of data (default: what the shape
    needs). Returns the member's uncompressed size."""
    header = npy_header(shape)
    left = math.prod(shape) * 8 if data_bytes is None else data_bytes
    zeros = bytes(1 << 20)
    with zipfile.ZipFile(npz, "a", compression=zipfile.ZIP_DEFLATED) as archive:
        with archive.open(f"{key}.npy", "w", force_zip64=True) as out:
            out.write(header)
            while left:
                n = min(left, len(zeros))
                out.write(zeros[:n])
                left -= n
        return archive.getinfo(f"{key}.npy").file_size


def drop_member(npz: Path, key: str) -> None:
    with zipfile.ZipFile(npz) as archive:
        items = [(i.filename, archive.read(i)) for i in archive.infolist() if i.filename != f"{key}.npy"]
    with zipfile.ZipFile(npz, "w") as archive:
        for name, raw in items:
            archive.writestr(name, raw)


def traced_peak(call) -> int:
    """Peak bytes traced (Python objects and numpy buffers) while ``call()`` runs."""
    tracemalloc.start()
    try:
        call()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def refusal(call) -> tuple[str, int]:
    """(message of the SourceError ``call()`` raises, peak bytes traced meanwhile)."""
    caught = []

    def run():
        with pytest.raises(SourceError) as info:
            call()
        caught.append(str(info.value))

    peak = traced_peak(run)
    return caught[0], peak


@pytest.fixture(scope="module")
def bomb_npz(tmp_path_factory) -> Path:
    """A valid AMASS file plus an unread 300 MB member of zeros (about 300 KB compressed)."""
    path = amass_npz(tmp_path_factory.mktemp("bomb") / "amass" / "S1" / "walk_poses.npz")
    size = add_zero_member(path, "bomb", (BOMB_BYTES // 8,))
    assert size > BOMB_BYTES and path.stat().st_size < 4 << 20
    return path


def test_an_unread_zip_bomb_member_costs_no_memory(bomb_npz):
    """Peak RSS of the read, in a fresh process. VmHWM rather than getrusage's ru_maxrss: Linux
    carries ru_maxrss across exec, so a child would start at pytest's own peak."""
    code = ("from pathlib import Path\nfrom mob_builder.corpora import get_corpus\n"
            "def peak():\n"
            "    line = next(l for l in open('/proc/self/status') if l.startswith('VmHWM:'))\n"
            "    return int(line.split()[1]) * 1024\n"
            "before = peak()\n"
            f"(seq,) = get_corpus('amass').read(Path({str(bomb_npz)!r}), Path({str(bomb_npz.parents[1])!r}))\n"
            "print(before, peak(), seq.num_frames)\n")
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=300,
                          env={"PYTHONPATH": str(CODE), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr[-2000:]
    before, after, frames = map(int, done.stdout.split())
    assert frames == 40
    assert after - before < BOMB_BYTES // 10, \
        f"peak RSS grew by {after - before:,} bytes reading a file with a {BOMB_BYTES:,}-byte unread member"


def test_a_read_member_over_the_limit_is_refused_by_size_before_it_is_read(tmp_path, monkeypatch):
    path = amass_npz(tmp_path / "amass" / "big_poses.npz")
    drop_member(path, "poses")
    size = add_zero_member(path, "poses", ((32 << 20) // (156 * 8), 156))
    monkeypatch.setattr(readers, "MAX_MEMBER_BYTES", 8 << 20)
    message, peak = refusal(lambda: get_corpus("amass").read(path, tmp_path / "amass"))
    assert str(path) in message and "poses.npy" in message, message
    assert f"{size:,} bytes" in message and f"limit of {8 << 20:,} bytes" in message, message
    assert peak < 4 << 20, f"{peak:,} bytes allocated before the refusal"


def test_the_members_read_together_are_bounded_per_file(tmp_path):
    path = tmp_path / "two.npz"
    np.savez(path, a=np.zeros(300_000), b=np.zeros(300_000))  # 2.4 MB each
    with pytest.raises(SourceError, match=r"members a, b unpack to [\d,]+ bytes, over the limit of 4,000,000 bytes "
                                          r"per file"):
        readers.read_npz(path, required=("a", "b"), max_member_bytes=3_000_000, max_file_bytes=4_000_000)
    assert readers.read_npz(path, required=("a",), max_file_bytes=4_000_000)["a"].shape == (300_000,)


@pytest.mark.parametrize("declared, holds", [
    ((200_000, 156), 40 * 156 * 8),  # claims 250 MB, holds 50 KB
    ((10, 156), 40 * 156 * 8),  # claims less than it holds
])
def test_an_npz_whose_header_lies_about_its_size_is_refused_before_allocating(declared, holds, tmp_path):
    path = amass_npz(tmp_path / "amass" / "liar_poses.npz")
    drop_member(path, "poses")
    add_zero_member(path, "poses", declared, data_bytes=holds)
    message, peak = refusal(lambda: get_corpus("amass").read(path, tmp_path / "amass"))
    assert "poses.npy" in message and f"header says {list(declared)}" in message, message
    assert f"holds {holds:,} bytes" in message, message
    assert peak < 4 << 20, f"{peak:,} bytes allocated before the refusal"


def test_an_amass_smplx_file_with_an_object_member_nobody_reads_ingests(tmp_path):
    root = tmp_path / "amass"
    poses = np.zeros((40, 165))
    poses[:, 0] = np.pi / 2  # upright in the z-up world
    amass_npz(root / "S1" / "walk_stageii.npz", poses=poses, mocap_framerate=None, rate_key="mocap_frame_rate",
              surface_model_type=np.array("smplx"),
              markers_latent_vids=np.array({"C7": 3832, "LFHD": 523}, dtype=object))
    (seq,) = get_corpus("amass").read(root / "S1" / "walk_stageii.npz", root)
    assert seq.family == "smplx" and seq.num_frames == 40
    summary = ingest(root, tmp_path / "mob.zarr", corpus="amass", workers=0, progress=False)
    assert summary.ingested_files == 1 and not summary.failed, summary.failed


def test_an_object_array_in_a_read_key_is_still_refused(tmp_path):
    path = amass_npz(tmp_path / "amass" / "obj_poses.npz", betas=np.array({"x": 1}, dtype=object))
    with pytest.raises(SourceError, match="array 'betas' holds Python objects"):
        get_corpus("amass").read(path, tmp_path / "amass")


def test_joblib_and_pickle_files_are_bounded(tmp_path, monkeypatch):
    modules = fixture_modules()
    root = tmp_path / "flag3d"
    sources = modules["flag3d"].write(root, modules["flag3d"].references(np.random.default_rng(0)))
    bomb = sources[0]
    bomb.write_bytes(zlib.compress(pickle.dumps({"poses": bytes(32 << 20)}, protocol=4)))
    assert bomb.stat().st_size < 1 << 20
    monkeypatch.setattr(readers, "MAX_FILE_BYTES", 4 << 20)
    message, peak = refusal(lambda: get_corpus("flag3d").read(bomb, root))
    assert str(bomb) in message and f"more than {4 << 20:,} bytes" in message, message
    assert peak < 12 << 20, f"{peak:,} bytes decompressed before the refusal"

    big = tmp_path / "big.pkl"
    big.write_bytes(pickle.dumps({"poses": np.zeros(1 << 20)}, protocol=4))  # 8 MB
    with pytest.raises(SourceError, match=rf"is {big.stat().st_size:,} bytes, over the limit of {4 << 20:,} bytes"):
        readers.load_pickle(big)


# --- sequence length -----------------------------------------------------------------------------


class _NoBody:
    """A body model that fails the test if anything touches it."""

    def __getattr__(self, name):
        raise AssertionError(f"body.{name} used: the sequence was processed before its length was checked")


def test_a_sequence_over_the_default_hour_is_refused_before_any_work():
    from mob_builder.process import process_sequence

    frames = 3602  # 3601 s at 1 fps
    seq = MotionSequence(poses=np.zeros((frames, 52, 3), np.float32), trans=np.zeros((frames, 3), np.float32),
                         betas=np.zeros(10, np.float32), gender="neutral", fps=1.0, family="smplh",
                         source="long/one_hour_poses.npz", corpus="amass")
    with pytest.raises(SourceError, match=r"long/one_hour_poses.npz: sequence is 3,601.0 s long \(3,602 frames at "
                                          r"1 fps\), over the limit of 3600 s"):
        process_sequence(seq, _NoBody())


def test_max_seconds_from_the_ingest_cli_refuses_a_long_file_and_a_rerun_takes_it(tmp_path):
    root, out = tmp_path / "amass", tmp_path / "mob.zarr"
    amass_npz(root / "S1" / "walk_poses.npz", num_frames=40, fps=120.0)  # 0.325 s
    args = ["ingest", str(root), "--out", str(out), "--workers", "0", "--no-progress"]
    result = CliRunner().invoke(app, args + ["--max-seconds", "0.2"])
    assert result.exit_code == 1, result.output
    (failed,) = MobStore(str(out)).report["failed"]
    assert failed["source_id"] == "S1/walk_poses.npz"
    assert "0.3 s long (40 frames at 120 fps), over the limit of 0.2 s (--max-seconds)" in failed["reason"], failed
    again = CliRunner().invoke(app, args + ["--max-seconds", "10", "--retry-failed"])
    assert again.exit_code == 0, again.output
    assert list(MobStore(str(out)).table["source_path"]) == ["S1/walk_poses.npz"]


def test_max_seconds_reaches_the_build_command(tmp_path):
    modules = fixture_modules()
    entry = next(e for e in load_build_manifest(MANIFEST_DIR / "mob.yaml").corpora if e.name == "samp")
    sources = modules["samp"].write(tmp_path / "data" / entry.path,
                                    modules["samp"].references(np.random.default_rng(0)))
    result = CliRunner().invoke(app, ["build", str(MANIFEST_DIR / "mob.yaml"), "--data-root", str(tmp_path / "data"),
                                      "--out", str(tmp_path / "mob.zarr"), "--only", "samp", "--workers", "0",
                                      "--no-progress", "--max-seconds", "0.01"])
    assert "| samp       | built" in result.output and result.exit_code == len(sources), result.output
    reasons = [f["reason"] for f in MobStore(str(tmp_path / "mob.zarr")).report["failed"]]
    assert len(reasons) == len(sources) and all("over the limit of 0.01 s" in r for r in reasons), reasons


# --- progress inside a long file ------------------------------------------------------------------


def test_process_sequence_reports_frames_posed_and_voxelized(mannequin):
    from mob_builder.process import process_sequence

    poses = np.zeros((45, 52, 3), np.float32)
    poses[:, 0, 0] = np.pi / 2
    seq = MotionSequence(poses=poses, trans=np.zeros((45, 3), np.float32), betas=np.zeros(10, np.float32),
                         gender="neutral", fps=30.0, family="smplh", source="p.npz", corpus="amass")
    calls = []
    process_sequence(seq, mannequin, chunk=8, progress=lambda *a: calls.append(a))
    for stage in ("posing", "voxelizing"):
        done = [d for s, d, total in calls if s == stage]
        assert done == sorted(done) and done[-1] == 45 and len(done) == math.ceil(45 / 8), (stage, calls)
        assert {total for s, _, total in calls if s == stage} == {45}


def test_an_in_process_ingest_shows_frames_within_a_file(tmp_path, capsys):
    root = tmp_path / "amass"
    amass_npz(root / "S1" / "walk_poses.npz", num_frames=120, fps=120.0)
    ingest(root, tmp_path / "mob.zarr", corpus="amass", workers=0, progress=True)
    err = capsys.readouterr().err
    assert "posing" in err and "frame" in err, err[-500:]
