"""Store access is owned by ``mob_builder/store/``: the windows schema is one table that the written
stores match, windows compute never touches zarr, and a sequence's rows are sliced in one place."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from mob_builder.errors import StoreError
from mob_builder.store.reader import MobStore, frame_rows, volume_bytes

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO / "tests" / "data" / "store_v1.zarr"  # written by commit 4a93978, before this layout


def _imports(path: Path) -> set[str]:
    """Top-level module names and full dotted names imported anywhere in ``path``."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
    return names


def test_windows_compute_imports_neither_zarr_nor_store():
    code = ("import sys, mob_builder.canonical.windows as w; w.sequence_windows; "
            "print(sorted(m for m in sys.modules if m == 'zarr' or m.startswith('mob_builder.store')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True,
                         env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert out.stdout.strip() == "[]"


def test_only_store_opens_zarr_and_validate_imports_no_upper_module():
    # hoi_controller/data.py's ShardReader moves into store/ in a separate change
    allowed = {REPO / "hoi_controller" / "data.py"}
    offenders = []
    for folder in ("mob_builder", "pipeline", "hoi_controller"):
        for path in (REPO / folder).rglob("*.py"):
            if path in allowed or (REPO / "mob_builder" / "store") in path.parents:
                continue
            if any(n == "zarr" or n.startswith("zarr.") for n in _imports(path)):
                offenders.append(str(path.relative_to(REPO)))
    assert offenders == []
    upward = [n for n in _imports(REPO / "mob_builder" / "store" / "validate.py")
              if n.startswith("mob_builder.") and not n.startswith(("mob_builder.store", "mob_builder.canonical",
                                                                   "mob_builder.conventions", "mob_builder.errors"))]
    assert upward == []


def _check_against_schema(root: zarr.Group) -> int:
    """Every windows and statistics array of the store at ``root`` has the schema's name, dtype,
    trailing shape and dimension names, and nothing else is stored there; returns arrays checked."""
    from mob_builder.store.schema import RUN_COLUMNS, stats_columns, window_columns
    from mob_builder.store.windows import stats_group, windows_group

    checked = 0

    def check(group: zarr.Group, parts):
        """``parts``: (columns, leading length or None for none) of everything in ``group``."""
        nonlocal checked
        assert sorted(group.array_keys()) == sorted(c.name for columns, _ in parts for c in columns)
        for columns, lead in parts:
            for c in columns:
                array = group[c.name]
                assert np.dtype(array.dtype) == np.dtype(c.dtype), c.name
                assert array.shape == ((lead,) if lead is not None else ()) + c.tail, c.name
                assert tuple(array.metadata.dimension_names) == c.dims, c.name
                checked += 1

    for entry in root.attrs["mob_index"]["shards"]:
        group = root[f"shards/{entry['name']}/{windows_group(entry)}"]
        check(group, [(window_columns(), entry["windows"]["windows"]), (RUN_COLUMNS, entry["windows"]["runs"])])
        check(group["stats"], [(stats_columns(), None)])
    check(root[stats_group(root.attrs.asdict())], [(stats_columns(root=True), None)])
    return checked


def test_schema_describes_a_store_written_before():
    assert _check_against_schema(zarr.open_group(str(FIXTURE), mode="r")) == 2 * (12 + 4 + 6) + 6


def test_schema_describes_what_the_windows_writer_writes(tmp_path):
    import shutil

    from pipeline.windows import build_windows

    store = tmp_path / "rebuilt.zarr"
    shutil.copytree(FIXTURE, store)
    build_windows(str(store), workers=0, progress=False, force=True)  # written again by today's writer
    assert _check_against_schema(zarr.open_group(str(store), mode="r")) == 2 * (12 + 4 + 6) + 6


def test_schema_table_widths_follow_the_layouts():
    from mob_builder.canonical.features import HISTORY_LAYOUT, STATE_LAYOUT, TARGET_LAYOUT
    from mob_builder.canonical.occupancy import CELLS
    from mob_builder.store.schema import windows_table

    table = windows_table()
    for name, width in (("x", STATE_LAYOUT.width), ("h", HISTORY_LAYOUT.width), ("y", TARGET_LAYOUT.width),
                        ("occupancy", -(-CELLS**3 // 8))):
        row = table.split(f"| `windows/{name}` | ")[1].split("\n")[0]
        assert f"[W, {width}]" in row
        assert f"| `windows/stats/{name}_sum` | float64 | [{width}] |" in table or name == "occupancy"


def test_rows_of_a_sequence_are_its_frames_and_volume():
    store = MobStore(str(FIXTURE))
    for shard in store.shard_names:
        table = store.sequence_table(shard)
        frames = np.asarray(store.shard(shard)["frame/joints"][...])
        bits = np.asarray(store.shard(shard)["occupancy/bits"][...])
        start = 0
        for row in range(len(table["sequence_id"])):  # brute force: the running sums of the counts
            count = int(table["frame_count"][row])
            assert frame_rows(table, row) == slice(start, start + count)
            np.testing.assert_array_equal(store.read(shard, row).joints, frames[start:start + count])
            start += count
        assert start == len(frames)
        ends = np.cumsum(table["occ_nbytes"])
        assert [volume_bytes(table, r) for r in range(len(ends))] == \
            [slice(int(e - n), int(e)) for e, n in zip(ends, table["occ_nbytes"])]
        assert int(ends[-1]) == len(bits)


def test_layout_version_check_names_what_and_both_versions():
    from mob_builder.canonical.features import FEATURE_LAYOUT_VERSION, check_layout_version, layout_version_problem

    assert layout_version_problem(FEATURE_LAYOUT_VERSION, "windows") is None
    check_layout_version(FEATURE_LAYOUT_VERSION, "windows", StoreError)
    with pytest.raises(StoreError, match=rf"^store/shards/a: windows of feature layout v99; this code uses "
                                         rf"v{FEATURE_LAYOUT_VERSION} \(rebuild\)$"):
        check_layout_version(99, "store/shards/a: windows", StoreError, " (rebuild)")
