"""The store format is a public contract: a store written before (tests/data/store_v1.zarr, made by
commit 4a93978) opens, validates, streams, trains and takes new shards with today's code."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from hoi_controller.config import load_config
from hoi_controller.data import WindowDataset
from hoi_controller.train import RunOptions, train
from mob_builder.demo import write_demo_corpus
from mob_builder.store.reader import MobStore
from mob_builder.store.validate import validate_store
from pipeline.ingest import ingest

FIXTURE = Path(__file__).parent / "data" / "store_v1.zarr"


@pytest.fixture()
def old_store(tmp_path) -> Path:
    copy = tmp_path / "store_v1.zarr"
    shutil.copytree(FIXTURE, copy)
    return copy


def test_old_store_opens_and_validates(old_store):
    store = MobStore(str(old_store))
    assert len(store.index) == 2 and len(store) == 2
    assert sum(e["windows"]["windows"] for e in store.index) == 430
    problems = validate_store(str(old_store))
    assert [p for p in problems if p.level == "error"] == [], problems
    seq = store.read(store.shard_names[0], 0)
    assert seq.joints.shape[1:] == (22, 3) and seq.scene.dtype == bool and seq.scene.any() and not seq.scene.all()


def test_old_store_streams_and_trains(old_store, tmp_path):
    dataset = WindowDataset([str(old_store)], split="all", batch_size=8, seed=0)
    batch = next(iter(dataset))
    assert batch["x"].shape == (8, 5, 269) and np.isfinite(batch["x"].numpy()).all()
    config = load_config(None, ["train.batch_size=8", "train.num_workers=0", "train.log_every=1"], preset="tiny")
    summary = train(config, RunOptions(stores=[str(old_store)], out=tmp_path / "run", max_steps=2,
                                       progress=False, tensorboard=False))
    assert [r["step"] for r in summary["history"]] == [1, 2]
    assert all(np.isfinite(r["total"]) for r in summary["history"])


def test_old_store_takes_new_shards(old_store, tmp_path):
    write_demo_corpus(tmp_path / "more" / "extra", n=1, seed=1)  # other paths: other sequence ids
    ingest(tmp_path / "more", old_store, "amass", workers=0, progress=False)
    store = MobStore(str(old_store))
    assert len(store.index) > 2
    problems = validate_store(str(old_store))
    assert [p for p in problems if p.level == "error"] == [], problems
