"""The loader's seams: WindowLoader's reused shared-memory blocks (only a slot crosses from a worker,
kept batches stay intact), reader threads that end with their reader, no zarr outside store/."""

import ast
import gc
import threading
from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader

from hoi_controller.data import WindowDataset, WindowLoader
from tests.factories import walk_store


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return walk_store(tmp_path_factory, 4, 90, shard_size=1, mirror=True)


def dataset(store):
    return WindowDataset(store, split="all", batch_size=20, buffer_size=40, seed=5)


def flat(batch) -> dict:
    out = {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}
    out.update({f"volumes.{k}": getattr(batch["volumes"], k) for k in ("bits", "offsets", "shapes", "origins", "units")})
    return out


def same(a: list, b: list) -> None:
    assert len(a) == len(b) > 4
    for x, y in zip(a, b):
        fx, fy = flat(x), flat(y)
        assert fx.keys() == fy.keys()
        for k in fx:
            assert torch.equal(fx[k], fy[k]), k
        assert (x["worker"], x["batch_index"]) == (y["worker"], y["batch_index"])


def test_dropped_batches_come_back_in_reused_blocks_with_the_same_values(store):
    """A loop that drops each batch gets almost every batch in a block its worker already sent."""
    expected = [{k: v.clone() for k, v in flat(b).items()} for b in DataLoader(dataset(store), batch_size=None,
                                                                              num_workers=2)]
    loader = WindowLoader(dataset(store), num_workers=2)
    seen = []
    for batch in loader:
        seen.append({k: v.clone() for k, v in flat(batch).items()})
        del batch
    assert len(seen) == len(expected) > 8
    for x, y in zip(seen, expected):
        assert all(torch.equal(x[k], y[k]) for k in y)
    counts = loader.ring_counts
    assert counts["new"] <= 2 * 4 and counts["reused"] >= len(seen) - 2 * 4 and counts["reused"] > 0


def test_kept_batches_are_never_overwritten(store):
    """Keeping every batch (more than a ring holds) leaves each exactly as the plain transport gives it."""
    plain = list(DataLoader(dataset(store), batch_size=None, num_workers=2))
    loader = WindowLoader(dataset(store), num_workers=2)
    kept = list(loader)
    gc.collect()
    same(kept, plain)
    assert loader.ring_counts["fresh"] > 0  # the ring ran full, batches went in fresh buffers


def test_a_kept_tensor_holds_its_block(store):
    """One tensor kept from a batch keeps the whole block out of the ring until it is dropped."""
    loader = WindowLoader(dataset(store), num_workers=2)
    it = iter(loader)
    first = next(it)
    x, bits = first["x"], first["volumes"].bits
    snapshot = x.clone(), bits.clone()
    del first
    rest = [flat(b)["x"].sum() for b in it]  # drops every later batch
    assert len(rest) > 8
    assert torch.equal(x, snapshot[0]) and torch.equal(bits, snapshot[1])


def test_reader_threads_end_with_the_epoch(store):
    """The shard reader's threads belong to the reader: none are left once an epoch is read."""
    assert list(dataset(store))
    assert not [t.name for t in threading.enumerate() if t.name.startswith("mob-read")]


def test_the_controller_opens_no_zarr():
    """Only mob_builder/store/ opens zarr: no hoi_controller module imports zarr or dask."""
    root = Path(__file__).resolve().parents[1] / "hoi_controller"
    found = []
    for path in sorted(root.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            found += [f"{path.name}: {n}" for n in names if n.split(".")[0] in ("zarr", "dask")]
    assert found == []
