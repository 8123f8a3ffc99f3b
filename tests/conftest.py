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
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def require_shared() -> Path:
    if not SHARED.is_dir():
        if os.environ.get("MOB_REQUIRE_SHARED") == "1":
            pytest.fail(f"MOB_REQUIRE_SHARED=1 but {SHARED} is missing")
        pytest.skip(f"{SHARED} not present")
    return SHARED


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

    return write(tmp_path_factory.mktemp("walk-corpus") / "amass", len(WALK_RATES), WALK_FRAMES, fps=WALK_RATES)


@pytest.fixture(scope="session")
def bare_store(walk_corpus, tmp_path_factory):
    """The shared walks ingested one per shard (3 shards, one sequence each), without windows."""
    from tests.factories import build_store

    out = build_store(walk_corpus, tmp_path_factory.mktemp("bare") / "mob.zarr", len(WALK_RATES), windows=False,
                      shard_size=1)
    yield from _unchanged(out)


@pytest.fixture(scope="session")
def walk_store(bare_store, tmp_path_factory):
    """:func:`bare_store` with training windows (hard contacts) and statistics."""
    import shutil

    from pipeline.windows import build_windows

    out = tmp_path_factory.mktemp("walk") / "mob.zarr"
    shutil.copytree(bare_store, out)
    build_windows(str(out), workers=0, progress=False)
    yield from _unchanged(out)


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
    from tests.factories import walk_store as build

    out = build(tmp_path_factory, 6, 90, shard_size=1, test_fraction=0.3, mirror=True)
    yield from _unchanged(out)


@pytest.fixture(scope="session")
def demo_store(tmp_path_factory):
    """The demo corpus's first 4 motions (walks, sit, crouch) with windows: the store the
    training tests' loss must fall on."""
    from mob_builder.demo import write_demo_corpus
    from pipeline.ingest import ingest
    from pipeline.windows import build_windows

    root = tmp_path_factory.mktemp("demo")
    write_demo_corpus(root / "demo", n=4, seed=0)
    ingest(root / "demo", root / "mob.zarr", "amass", workers=0, progress=False)
    build_windows(str(root / "mob.zarr"), workers=0, progress=False)
    yield from _unchanged(root / "mob.zarr")


@pytest.fixture(scope="session")
def tiny_checkpoint(demo_store, tmp_path_factory) -> Path:
    """A checkpoint of the ``tiny`` config trained 3 iterations on :func:`demo_store` (what running,
    evaluating and serving a controller need; not a good controller)."""
    from hoi_controller.config import load_config
    from hoi_controller.train import RunOptions, train

    config = load_config(None, ["train.batch_size=16", "train.num_workers=0"], preset="tiny")
    out = train(config, RunOptions(stores=[str(demo_store)], out=tmp_path_factory.mktemp("tiny-run"), max_steps=3,
                                   progress=False, tensorboard=False))
    return Path(out["checkpoint"])
