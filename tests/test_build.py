"""The full build: every corpus's fixture through ``mob-builder build``, manifests schema-checked."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from mob_builder.corpora import get_corpus
from mob_builder.errors import ManifestError
from mob_builder.manifest import (
    MANIFEST_DIR,
    corpus_manifests,
    load_build_manifest,
    load_corpus_manifest,
)
from mob_builder.store.reader import MobStore
from mob_builder.store.validate import validate_store
from pipeline.cli import app
from tests.corpus_fixtures import fixtures

FIXTURES = fixtures()
PAPER = {name: fixture for name, fixture in FIXTURES.items() if get_corpus(name).paper_corpus}


def test_corpora_command_lists_all_13_with_valid_manifests():
    result = CliRunner().invoke(app, ["corpora"])
    assert result.exit_code == 0, result.output
    rows = [line for line in result.output.splitlines() if line.startswith("| ") and "corpus" not in line]
    assert len(rows) == 13 and all(row.rstrip().endswith("| ok |") for row in rows), result.output
    assert "13 corpora" in result.output
    manifests = corpus_manifests()
    assert len(manifests) == 13
    assert all(m.format_source for m in manifests.values())
    assert [m.name for m in manifests.values() if not m.mirror] == ["amass"]  # paper: all but AMASS mirrored


def broken(tmp_path, change: dict, drop: str | None = None, name: str = "amass"):
    data = yaml.safe_load((MANIFEST_DIR / "corpora" / f"{name}.yaml").read_text())
    data.update(change)
    if drop:
        del data[drop]
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("change, drop, message", [
    ({"homepge": "x"}, "homepage", "unknown field 'homepge' (did you mean 'homepage'?)"),
    ({}, "licence", "missing field 'licence'"),
    ({"expected_sequences": "many"}, None, "field 'expected_sequences' must be an integer"),
    ({"mirror": True}, None, "field 'mirror' is True but adapter 'amass' says False"),
    ({"family": "smplz"}, None, "field 'family' must be smpl, smplh or smplx"),
    ({"format_source": [{"repository": "a/b"}]}, None, "missing field format_source[0].'file'"),
    ({"adapter": "amas"}, None, "unknown corpus 'amas'"),
])
def test_manifest_errors_name_the_file_and_the_field(tmp_path, change, drop, message):
    path = broken(tmp_path, change, drop)
    with pytest.raises(ManifestError) as err:
        load_corpus_manifest(path)
    assert str(err.value).startswith(f"{path}: ")
    assert message in str(err.value), str(err.value)


def test_build_manifest_errors(tmp_path):
    (tmp_path / "corpora").mkdir()
    for src in (MANIFEST_DIR / "corpora").glob("*.yaml"):
        (tmp_path / "corpora" / src.name).write_text(src.read_text())
    good = yaml.safe_load((MANIFEST_DIR / "mob.yaml").read_text())
    path = tmp_path / "mob.yaml"
    path.write_text(yaml.safe_dump(dict(good, corpora=good["corpora"] + [{"name": "humanml", "path": "X"}])))
    with pytest.raises(ManifestError, match="humanml"):
        load_build_manifest(path)
    path.write_text(yaml.safe_dump(dict(good, unit="fine")))
    with pytest.raises(ManifestError, match="field 'unit' must be a number"):
        load_build_manifest(path)
    path.write_text("corpora: [unclosed")
    with pytest.raises(ManifestError, match="not valid YAML"):
        load_build_manifest(path)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """Every corpus's fixture at its place below MOB_DATA_ROOT (per manifests/mob.yaml)."""
    root = tmp_path_factory.mktemp("mocap")
    manifest = load_build_manifest(MANIFEST_DIR / "mob.yaml")
    for entry in manifest.corpora:
        fixture = FIXTURES[entry.name]
        fixture.write(root / entry.path, fixture.references(np.random.default_rng(3)))
    return root


@pytest.mark.slow
def test_full_build_ingests_every_corpus_and_validates(data_root, tmp_path):
    out = tmp_path / "mob.zarr"
    args = ["build", str(MANIFEST_DIR / "mob.yaml"), "--data-root", str(data_root), "--out", str(out),
            "--workers", "0", "--no-progress"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    table = result.output
    for name in PAPER:
        assert f"| {name:<10} | built" in table, table
    assert "| total" in table
    rows = {cells[0]: cells[1:] for cells in ([c.strip() for c in line.strip("|").split("|")]
                                              for line in table.splitlines() if line.startswith("| "))}
    # (found, ingested, failed): MoSh++ stage-I files and SMPL+H shape.npz are found but skipped
    assert rows["amass"][1:4] == ["4", "2", "0"] and rows["circle"][1:4] == ["3", "2", "0"], table
    assert not [p for p in validate_store(str(out)) if p.level == "error"]
    store = MobStore(str(out))
    t = store.table
    for corpus in PAPER:
        mask = t["corpus"] == corpus
        originals, mirrored = int((mask & ~t["mirrored"]).sum()), int((mask & t["mirrored"]).sum())
        assert originals > 0, corpus
        assert mirrored == (0 if corpus == "amass" else originals), corpus
    # persons of one capture and mirrored copies share a split
    split = {}
    for corpus, capture, s in zip(t["corpus"], t["capture"], t["split"]):
        assert split.setdefault((corpus, capture), s) == s
    chi3d = t["capture"][t["corpus"] == "chi3d"]
    assert len(chi3d) > len(set(chi3d))  # two persons per CHI3D capture
    # a rerun does no new work
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0
    assert "|        0 |" in again.output and MobStore(str(out)).table["sequence_id"].shape == t["sequence_id"].shape


def test_build_reports_missing_corpora_and_goes_on(data_root, tmp_path):
    out = tmp_path / "mob.zarr"
    result = CliRunner().invoke(app, ["build", str(MANIFEST_DIR / "mob.yaml"), "--data-root", str(data_root / "AMASS"),
                                      "--out", str(out), "--workers", "0", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert result.output.count("missing") >= 13  # no corpus folder lies below AMASS/
    result = CliRunner().invoke(app, ["build", str(MANIFEST_DIR / "mob.yaml"), "--data-root", str(data_root),
                                      "--out", str(out), "--only", "samp,chi3d", "--workers", "0", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert set(MobStore(str(out)).table["corpus"]) == {"samp", "chi3d"}
    bad = CliRunner().invoke(app, ["build", str(MANIFEST_DIR / "mob.yaml"), "--data-root", str(data_root),
                                   "--only", "humanml"])
    assert bad.exit_code == 2 and "humanml" in bad.output


def test_corpus_layouts_use_the_build_manifest_paths():
    paths = {e.name: e.path for e in load_build_manifest(MANIFEST_DIR / "mob.yaml").corpora}
    assert set(paths) == set(corpus_manifests())
    for name, manifest in corpus_manifests().items():
        roots = {line.split("<MOB_DATA_ROOT>/")[1].split("/")[0] for line in manifest.layout.splitlines()
                 if "<MOB_DATA_ROOT>/" in line}
        assert roots == {paths[name]}, (name, roots)
