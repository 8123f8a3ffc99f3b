"""``mob-builder`` lives in ``pipeline.cli``: one BuildOptions made from the flags, each default in
one place, the stored frame rate a constant, and the documented exit codes."""

from __future__ import annotations

import ast
import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import tomllib
import typer
from typer.testing import CliRunner

import pipeline.build
import pipeline.ingest
from mob_builder.conventions import (
    CONTROLLER_FPS,
    CONTROLLER_STRIDE,
    DEFAULT_PADDING,
    DEFAULT_SHARD_SIZE,
    DEFAULT_UNIT,
    MAX_SEQUENCE_SECONDS,
    TARGET_FPS,
)
from mob_builder.errors import MobError, StoreError
from mob_builder.manifest import MANIFEST_DIR, BuildManifest, load_build_manifest
from mob_builder.record import VoxelSpec
from mob_builder.splits import DEFAULT_TEST_FRACTION
from mob_builder.store.lock import DEFAULT_LOCK_TIMEOUT
from mob_builder.store.writer import CONVENTIONS, create_or_open_store
from pipeline.build import BuildSummary
from pipeline.cli import app
from pipeline.ingest import IngestSummary
from pipeline.options import BuildOptions
from pipeline.tasks import BodySpec

REPO = Path(__file__).resolve().parents[1]
OLD_STORE = Path(__file__).parent / "data" / "store_v1.zarr"


def imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, at the top or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
    return found


def test_mob_builder_never_imports_pipeline_or_hoi_controller():
    offending = {str(path.relative_to(REPO)): sorted(m for m in imported_modules(path)
                                                     if m.split(".")[0] in ("pipeline", "hoi_controller"))
                 for path in sorted((REPO / "mob_builder").rglob("*.py"))}
    assert {k: v for k, v in offending.items() if v} == {}


def test_the_console_script_is_pipeline_cli():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["mob-builder"] == "pipeline.cli:main"
    assert not (REPO / "mob_builder" / "cli.py").exists()


class Captured(Exception):
    pass


def capture(monkeypatch, module, name: str) -> dict:
    """Replace ``module.name`` by a recorder of its arguments; the command then stops."""
    seen: dict = {}

    def record(*args, **kwargs):
        seen.update(args=args, kwargs=kwargs)
        raise Captured

    monkeypatch.setattr(module, name, record)
    return seen


def invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_ingest_flags_make_one_build_options(monkeypatch, tmp_path):
    seen = capture(monkeypatch, pipeline.ingest, "ingest")
    invoke("ingest", tmp_path, "--corpus", "amass", "--unit", "0.05", "--padding", "0.1", "--shard-size", "7",
           "--test-fraction", "0.25", "--mirror", "--max-seconds", "0", "--retry-failed", "--lock-timeout", "3",
           "--workers", "0", "--no-progress", "--limit", "5")
    assert seen["args"][3] == BuildOptions(
        spec=VoxelSpec(unit=0.05, padding=0.1), body_model="mannequin", shard_size=7, test_fraction=0.25,
        mirror=True, max_seconds=None, retry_failed=True, lock_timeout=3.0, workers=0, progress=False)
    assert seen["args"][:3] == (tmp_path, str(Path("mob.zarr").resolve()), "amass")  # store_location's
    assert seen["kwargs"] == {"limit": 5, "corpus_options": {}}


def test_cli_defaults_are_the_project_constants(monkeypatch, tmp_path):
    """Each default is defined once: the flags' defaults are BuildOptions' and the constants'."""
    seen = capture(monkeypatch, pipeline.ingest, "ingest")
    invoke("ingest", tmp_path)
    assert seen["args"][3] == BuildOptions(body_model="mannequin")
    assert BuildOptions() == BuildOptions(
        spec=VoxelSpec(unit=DEFAULT_UNIT, padding=DEFAULT_PADDING), shard_size=DEFAULT_SHARD_SIZE,
        test_fraction=DEFAULT_TEST_FRACTION, max_seconds=MAX_SEQUENCE_SECONDS, lock_timeout=DEFAULT_LOCK_TIMEOUT)
    defaults = {f.name: f.default for f in dataclasses.fields(BuildManifest) if f.default is not dataclasses.MISSING}
    assert (defaults["unit"], defaults["padding"], defaults["test_fraction"]) == \
        (DEFAULT_UNIT, DEFAULT_PADDING, DEFAULT_TEST_FRACTION)
    command = typer.main.get_command(app)
    for name in ("ingest", "build"):
        params = {p.name: p.default for p in command.commands[name].params}
        assert params["shard_size"] == DEFAULT_SHARD_SIZE and params["max_seconds"] == MAX_SEQUENCE_SECONDS


def test_build_flags_make_one_build_options_and_the_manifest_fills_the_rest(monkeypatch, tmp_path):
    seen = capture(monkeypatch, pipeline.build, "build")
    manifest = MANIFEST_DIR / "mob.yaml"
    invoke("build", manifest, "--data-root", tmp_path, "--model-dir", tmp_path, "--shard-size", "4",
           "--workers", "0", "--no-progress")
    options = seen["args"][3]
    assert options == BuildOptions(model_dir=str(tmp_path), shard_size=4, workers=0, progress=False)
    assert seen["kwargs"] == {"only": None}
    monkeypatch.undo()

    # build() itself: the manifest's unit, padding, test fraction and body model, with the flags' model folder
    given = {}
    monkeypatch.setattr(pipeline.build, "ingest", lambda *a, **k: given.update(options=a[3], **k) or IngestSummary(
        store="", corpus=""))
    root = tmp_path / "data"
    (root / load_build_manifest(manifest).corpora[0].path).mkdir(parents=True)
    summary = pipeline.build.build(manifest, root, tmp_path / "mob.zarr", options, only=["amass"])
    assert isinstance(summary, BuildSummary)
    build = load_build_manifest(manifest)
    assert given["options"].spec == VoxelSpec(unit=build.unit, padding=build.padding)
    assert given["options"].test_fraction == build.test_fraction
    assert given["options"].body() == BodySpec(build.body_model, str(tmp_path))
    assert given["mirror"] is False and given["options"].shard_size == 4  # AMASS: not mirrored (paper)


@pytest.mark.parametrize("flag, value, field", [("--test-fraction", "2", "test_fraction"),
                                                 ("--shard-size", "0", "shard_size"),
                                                 ("--workers", "-1", "workers")])
def test_a_bad_build_option_is_one_usage_error(tmp_path, flag, value, field):
    result = invoke("ingest", tmp_path, "--corpus", "amass", flag, value, "--no-progress")
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {field} must "), result.output
    with pytest.raises(MobError, match=field):
        BuildOptions(**{field: type(getattr(BuildOptions(), field))(value)})


def test_ingest_keyword_arguments_name_build_options_fields(tmp_path):
    with pytest.raises(TypeError, match="unknown build option.*shardsize"):
        pipeline.ingest.ingest(tmp_path, tmp_path / "mob.zarr", "amass", shardsize=3)
    assert BuildOptions().replace(body=BodySpec("smplx", "/m"), workers=0) == \
        BuildOptions(body_model="smplx", model_dir="/m", workers=0)


def test_the_stored_frame_rate_is_one_constant_and_the_format_is_unchanged(tmp_path):
    assert "fps" not in {f.name for f in dataclasses.fields(VoxelSpec)}
    assert CONTROLLER_STRIDE == 3 and CONTROLLER_STRIDE * CONTROLLER_FPS == TARGET_FPS
    # a new store's root attributes are those of a store written before, value for value and type for type
    new = create_or_open_store(tmp_path / "new.zarr", VoxelSpec()).attrs["mob"]
    old = json.loads((OLD_STORE / "zarr.json").read_text())["attributes"]["mob"]
    assert json.dumps(new["conventions"]) == json.dumps(old["conventions"])
    assert json.dumps(new["voxel_spec"]) == json.dumps(old["voxel_spec"])
    assert CONVENTIONS["fps"] == 30 and isinstance(CONVENTIONS["fps"], int)

    # a store that says another rate is refused (the rate is not a setting to mix)
    copy = tmp_path / "old.zarr"
    shutil.copytree(OLD_STORE, copy)
    meta = json.loads((copy / "zarr.json").read_text())
    meta["attributes"]["mob"]["voxel_spec"]["fps"] = 25
    (copy / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="built with fps=25"):
        create_or_open_store(copy, VoxelSpec())


def test_help_lists_the_exit_codes():
    result = invoke("--help")
    assert result.exit_code == 0
    text = " ".join(result.output.split())
    for line in ("0 success", "1 the run failed: validate found errors", "2 usage error: bad arguments",
                 "N ingest and build: N sources failed (at most 100"):
        assert line in text, line


def test_exit_codes_of_the_store_commands(tmp_path):
    missing, not_a_store = tmp_path / "missing.zarr", tmp_path / "folder"
    not_a_store.mkdir()
    for command in ("windows", "info", "render", "repair"):
        for path in (missing, not_a_store):
            result = invoke(command, path, *(("--workers", "0", "--no-progress") if command == "windows" else ()))
            assert result.exit_code == 2, (command, path, result.output)
            assert result.output.startswith(f"error: {path}"), (command, result.output)
    assert invoke("validate", missing).exit_code == 2
    assert invoke("validate", not_a_store).exit_code == 1  # not a MOB store: the answer of validation
    create_or_open_store(tmp_path / "empty.zarr", VoxelSpec())
    assert invoke("validate", tmp_path / "empty.zarr").exit_code == 0
