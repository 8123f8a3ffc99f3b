"""Shared fixtures.

* ``shared``: the ``../shared`` folder beside the repository (real public fixtures). Tests that
  use it skip when it is absent, and fail instead when ``MOB_REQUIRE_SHARED=1`` (as in CI).
* ``mannequin``: the embedded body model, loaded once per session.
* ``walk_path``: the real AMASS walk (SMPL-H, 120 fps) from ``../shared``.
* Stores, built once per session and read-only (teardown fails if a test changed one):
  ``bare_store`` (3 walks at 120 / 59.94 / 30 fps, one shard each, no windows; its corpus is
  ``walk_corpus``), ``walk_store`` (the same with windows and statistics), ``split_store``
  (6 mirrored walks with a test split), ``demo_store`` (4 demo motions with windows).
  ``store_copy`` is a private, writable copy of ``walk_store``.

The suite runs on two pytest-xdist workers (``-n 2`` in pyproject's addopts; ``-n 0`` runs it in
one process). So that they do not fight over the cores each process (and every subprocess a test
starts) uses one torch/OpenMP thread, the shared stores are built once per run by whichever worker
asks first (the other waits on a file lock and reuses them), and a test marked ``alone`` (one that
measures real time) runs while no other worker runs a test.
"""

from __future__ import annotations

import os

# before torch is imported anywhere: one intra-op thread per process (2 workers on 2 cores; a thread
# pool per worker would oversubscribe the machine and make every tensor op wait on the other worker)
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import fcntl  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def require_shared() -> Path:
    if not SHARED.is_dir():
        if os.environ.get("MOB_REQUIRE_SHARED") == "1":
            pytest.fail(f"MOB_REQUIRE_SHARED=1 but {SHARED} is missing")
        pytest.skip(f"{SHARED} not present")
    return SHARED


def pytest_configure(config):
    import sys

    if "torch" in sys.modules:  # imported before this file (a plugin): the variable came too late
        sys.modules["torch"].set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


def pytest_collection_modifyitems(config, items):
    """Files holding a ``slow`` test first, files holding an ``alone`` test last, the rest in
    collection order between: xdist (``--dist loadfile --no-loadscope-reorder``) hands files out in
    this order, so the long ones start while the other worker still has short files to run beside
    them, and an ``alone`` test does not wait for a long test on the other worker."""
    rank: dict = {}
    for item in items:
        marks = {m.name for m in item.iter_markers()}
        rank[item.path] = min(rank.get(item.path, 1), 0 if "slow" in marks else 1)
        if "alone" in marks:
            rank[item.path] = 2
    items.sort(key=lambda item: rank[item.path])


def _run_root(tmp_path_factory) -> Path | None:
    """The folder all xdist workers of this run share (None without xdist)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return None
    return tmp_path_factory.getbasetemp().parent


@contextmanager
def _flock(path: Path, mode: int):
    with open(path, "a+") as handle:
        fcntl.flock(handle, mode)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


@pytest.fixture(autouse=True)
def _alone_or_together(request, tmp_path_factory):
    """Under xdist, a test marked ``alone`` waits for the other worker's running test to end and
    keeps it from starting another until it is done; other tests run side by side.

    Two locks: every test holds ``run`` shared while it runs; an ``alone`` test takes ``gate``
    exclusively first (so no new test slips in while it waits) and then ``run`` exclusively."""
    root = _run_root(tmp_path_factory)
    if root is None:
        yield
        return
    gate, run = root / "alone.gate.lock", root / "alone.run.lock"
    if request.node.get_closest_marker("alone"):
        with _flock(gate, fcntl.LOCK_EX), _flock(run, fcntl.LOCK_EX):
            yield
    else:
        with _flock(gate, fcntl.LOCK_SH):
            handle = open(run, "a+")
            fcntl.flock(handle, fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()


def _built_once(tmp_path_factory, name: str, build) -> Path:
    """``build(folder)`` into a fresh folder and return it; under xdist the first worker to ask
    builds it in the run's shared folder (holding a lock) and the others reuse it."""
    root = _run_root(tmp_path_factory)
    if root is None:
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    folder = root / f"shared-{name}"
    with _flock(root / f"shared-{name}.lock", fcntl.LOCK_EX):
        if not (folder / ".built").is_file():
            import shutil

            shutil.rmtree(folder, ignore_errors=True)  # a half-built one (its builder failed)
            folder.mkdir()
            build(folder)
            (folder / ".built").touch()
    return folder


@pytest.fixture(scope="session")
def shared() -> Path:
    return require_shared()


@pytest.fixture(scope="session")
def walk_path(shared) -> Path:
    path = shared / "data/motion/amass/walk_female_120fps.npz"
    if not path.is_file():
        pytest.fail(f"{path} is missing from ../shared")
    return path


@pytest.fixture(scope="session")
def mannequin():
    from mob_builder.body import load_body_model

    return load_body_model("mannequin")


# --- shared stores ---------------------------------------------------------------------------
# Built once per session and shared by every module: a test must not change them (it copies one
# first, e.g. with ``store_copy``); teardown fails naming the store when a file under it changed.

#: The shared walks: one per shard, recorded at AMASS's three common rates, 1.5 s each at 30 fps.
WALK_RATES = (120.0, 59.94, 30.0)
WALK_FRAMES = 45


def _fingerprint(path: Path) -> dict[str, tuple[int, int]]:
    """relative path -> (size, mtime in ns) of every file under ``path``."""
    return {str(p.relative_to(path)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(path.rglob("*")) if p.is_file()}


def _unchanged(path: Path):
    """Yield ``path``; afterwards fail if any test changed a file under it."""
    before = _fingerprint(path)
    yield path
    after = _fingerprint(path)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    if changed:
        pytest.fail(f"a test changed the shared store {path} (copy it first): {changed[:5]}")


@pytest.fixture(scope="session")
def walk_corpus(tmp_path_factory) -> Path:
    """The AMASS-format folder of the shared walks (:data:`WALK_RATES`, :data:`WALK_FRAMES`)."""
    from tests.factories import walk_corpus as write

    folder = _built_once(tmp_path_factory, "walk-corpus",
                         lambda d: write(d / "amass", len(WALK_RATES), WALK_FRAMES, fps=WALK_RATES))
    return folder / "amass"


@pytest.fixture(scope="session")
def bare_store(walk_corpus, tmp_path_factory):
    """The shared walks ingested one per shard (3 shards, one sequence each), without windows."""
    from tests.factories import build_store

    folder = _built_once(tmp_path_factory, "bare", lambda d: build_store(walk_corpus, d / "mob.zarr", len(WALK_RATES),
                                                                          windows=False, shard_size=1))
    yield from _unchanged(folder / "mob.zarr")


@pytest.fixture(scope="session")
def walk_store(bare_store, tmp_path_factory):
    """:func:`bare_store` with training windows (hard contacts) and statistics."""
    import shutil

    from pipeline.windows import build_windows

    def build(folder: Path):
        shutil.copytree(bare_store, folder / "mob.zarr")
        build_windows(str(folder / "mob.zarr"), workers=0, progress=False)

    yield from _unchanged(_built_once(tmp_path_factory, "walk", build) / "mob.zarr")


@pytest.fixture
def store_copy(walk_store, tmp_path) -> Path:
    """A private copy of :func:`walk_store` that the test may change."""
    import shutil

    out = tmp_path / "mob.zarr"
    shutil.copytree(walk_store, out)
    return out


@pytest.fixture(scope="session")
def split_store(tmp_path_factory):
    """Six 3 s walks at 30 fps, mirrored, one shard each, ``test_fraction=0.3``, with windows: the
    loader's split and mirroring tests need mirrored copies and a test split, which
    :func:`walk_store` does not have."""
    from tests.factories import build_store, walk_corpus

    def build(folder: Path):
        corpus = walk_corpus(folder / "corpus" / "amass", 6, 90)
        build_store(corpus, folder / "mob.zarr", 6, shard_size=1, test_fraction=0.3, mirror=True)

    yield from _unchanged(_built_once(tmp_path_factory, "split", build) / "mob.zarr")


@pytest.fixture(scope="session")
def demo_store(tmp_path_factory):
    """The demo corpus's first 4 motions (walks, sit, crouch) with windows: the store the
    training tests' loss must fall on."""
    from mob_builder.demo import write_demo_corpus
    from pipeline.ingest import ingest
    from pipeline.windows import build_windows

    def build(root: Path):
        write_demo_corpus(root / "demo", n=4, seed=0)
        ingest(root / "demo", root / "mob.zarr", "amass", workers=0, progress=False)
        build_windows(str(root / "mob.zarr"), workers=0, progress=False)

    yield from _unchanged(_built_once(tmp_path_factory, "demo", build) / "mob.zarr")


@pytest.fixture(scope="session")
def tiny_checkpoint(demo_store, tmp_path_factory) -> Path:
    """A checkpoint of the ``tiny`` config trained 3 iterations on :func:`demo_store` (what running,
    evaluating and serving a controller need; not a good controller)."""
    from hoi_controller.config import load_config
    from hoi_controller.train import RunOptions, train

    def build(folder: Path):
        config = load_config(None, ["train.batch_size=16", "train.num_workers=0"], preset="tiny")
        out = train(config, RunOptions(stores=[str(demo_store)], out=folder / "run", max_steps=3, progress=False,
                                       tensorboard=False))
        (folder / "checkpoint.txt").write_text(str(Path(out["checkpoint"]).relative_to(folder)))

    folder = _built_once(tmp_path_factory, "tiny-run", build)
    return folder / (folder / "checkpoint.txt").read_text()
