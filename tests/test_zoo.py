"""The model zoo: register from a report, verify, download (file://) into a cache, refuse damaged
or pickled files without running them."""

from __future__ import annotations

import builtins
import hashlib
import json
import shutil

import pytest
import torch
from typer.testing import CliRunner

from hoi_controller import zoo
from hoi_controller.config import PRESETS
from hoi_controller.model import Controller
from hoi_controller.zoo.cli import app
from hoi_controller.zoo.weights import WeightsError, build_controller, read_weights, write_weights


@pytest.fixture
def private_zoo(tmp_path, monkeypatch):
    """An empty registry and cache of the test's own."""
    registry = tmp_path / "zoo" / "registry.json"
    registry.parent.mkdir()
    registry.write_text(json.dumps({"format": 1, "models": {}}))
    monkeypatch.setenv("HOI_ZOO_REGISTRY", str(registry))
    monkeypatch.setenv("HOI_ZOO_CACHE", str(tmp_path / "cache"))
    return registry


@pytest.fixture
def weights_file(tmp_path):
    torch.manual_seed(0)
    model = Controller(PRESETS["tiny"].model)
    return write_weights(tmp_path / "run" / "tiny.safetensors", model.state_dict(), PRESETS["tiny"],
                         {"step": 3, "stores": [], "code_version": "test"})


def report_for(path, folder):
    """A report as hoi-eval writes its header, for the checkpoint at ``path``."""
    folder.mkdir(parents=True, exist_ok=True)
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    row = {"clips": 2, "suc": 50.0, "dt": 12.5, "time": 1.2, "fs": 3.0, "pen": 4.0, "erp": 1.5}
    (folder / "metrics.json").write_text(json.dumps({
        "checkpoint": {"source": str(path), "sha256": sha}, "rows": {"model": row, "gt": dict(row, suc=100.0)},
        "stores": [{"store": "demo", "content_hash": "ab" * 32}], "clips": 2, "split": "test", "seed": 0}))
    return folder


def test_weights_round_trip_and_rebuild_the_same_network(weights_file):
    weights = read_weights(weights_file)
    model = build_controller(weights.state, weights.config, str(weights_file))
    reference = Controller(PRESETS["tiny"].model)
    torch.manual_seed(0)
    reference = Controller(PRESETS["tiny"].model)
    for key, value in reference.state_dict().items():
        assert torch.equal(model.state_dict()[key], value), key
    assert weights.config == PRESETS["tiny"] and weights.meta["step"] == 3


def test_register_verify_list_show(private_zoo, weights_file, tmp_path):
    report = report_for(weights_file, tmp_path / "report")
    runner = CliRunner()
    result = runner.invoke(app, ["register", str(weights_file), "--eval", str(report), "--name", "t1"])
    assert result.exit_code == 0, result.output
    item = json.loads(private_zoo.read_text())["models"]["t1"]
    shipped = private_zoo.parent / item["file"]
    assert item["sha256"] == hashlib.sha256(shipped.read_bytes()).hexdigest()
    assert item["metrics"]["model"]["suc"] == 50.0 and item["eval"]["clips"] == 2
    assert item["config"]["model"]["d_model"] == PRESETS["tiny"].model.d_model
    assert runner.invoke(app, ["verify", "t1"]).exit_code == 0
    listed = runner.invoke(app, ["list"])
    assert "t1" in listed.output and "Suc % 50.00" in listed.output and "Time s 1.20" in listed.output
    assert json.loads(runner.invoke(app, ["show", "t1"]).output)["sha256"] == item["sha256"]
    unknown = runner.invoke(app, ["show", "nope"])
    assert unknown.exit_code == 1 and "no model 'nope'" in unknown.output and "t1" in unknown.output


def test_register_refuses_a_report_of_another_checkpoint(private_zoo, weights_file, tmp_path):
    other = tmp_path / "other.safetensors"
    shutil.copy(weights_file, other)
    with open(other, "ab") as f:
        f.write(b" ")
    report = report_for(other, tmp_path / "report")
    with pytest.raises(zoo.ZooError, match="evaluated a checkpoint with sha256"):
        zoo.register(weights_file, report, "t2")
    assert json.loads(private_zoo.read_text())["models"] == {}


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_verify_names_the_file_and_both_hashes(private_zoo, weights_file, tmp_path, damage):
    item = zoo.register(weights_file, report_for(weights_file, tmp_path / "report"), "t3")
    shipped = private_zoo.parent / item["file"]
    data = bytearray(shipped.read_bytes())
    if damage == "flip":
        data[-10] ^= 0xFF
    else:
        data = data[: len(data) // 2]
    shipped.write_bytes(bytes(data))
    bad = hashlib.sha256(bytes(data)).hexdigest()
    result = CliRunner().invoke(app, ["verify", "t3"])
    assert result.exit_code == 1
    text = " ".join(result.output.split())
    assert str(shipped) in text and item["sha256"] in text and bad in text


def test_download_over_file_url_into_the_cache(private_zoo, weights_file, tmp_path):
    item = zoo.register(weights_file, report_for(weights_file, tmp_path / "report"), "t4")
    served = tmp_path / "served.safetensors"
    shipped = private_zoo.parent / item["file"]
    shutil.move(shipped, served)  # not shipped: only downloadable
    registry = json.loads(private_zoo.read_text())
    registry["models"]["t4"]["url"] = served.as_uri()
    private_zoo.write_text(json.dumps(registry))
    assert zoo.local_path("t4") is None
    path = zoo.download("t4", progress=False)
    assert path.parent == tmp_path / "cache" and zoo.verify("t4") == path
    content = served.read_bytes()
    served.unlink()  # offline: the cached copy is used
    assert zoo.download("t4", progress=False) == path

    # a server with a corrupted or truncated file: refused, the cache keeps nothing
    path.unlink()
    data = bytearray(content)
    data[-5] ^= 1
    served.write_bytes(bytes(data))
    with pytest.raises(zoo.ZooError, match="does not match the registry's"):
        zoo.download("t4", progress=False)
    served.write_bytes(bytes(data[:1000]))
    with pytest.raises(zoo.ZooError, match="truncated download"):
        zoo.download("t4", progress=False)
    assert not list((tmp_path / "cache").iterdir())


class WritesAFile:
    """Unpickling this opens (creates) a file: proof that a loader ran code from the checkpoint."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (builtins.open, (str(self.path), "w"))


def test_pickled_payloads_are_refused_without_running(private_zoo, tmp_path):
    marker = tmp_path / "ran"
    evil = tmp_path / "evil.pt"
    torch.save({"checkpoint_version": 2, "model": WritesAFile(marker)}, evil)
    report = report_for(evil, tmp_path / "report")
    result = CliRunner().invoke(app, ["register", str(evil), "--eval", str(report), "--name", "evil"])
    assert result.exit_code == 1 and "refused" in result.output and "io.open" in result.output
    assert not marker.exists()
    # a safetensors name on a pickle is refused by the format, not loaded
    disguised = tmp_path / "evil.safetensors"
    shutil.copy(evil, disguised)
    with pytest.raises(WeightsError, match="not a readable safetensors"):
        read_weights(disguised)
    assert not marker.exists()


def test_shipped_demo_tiny_verifies_and_loads_by_name(monkeypatch):
    """``make zoo-demo``'s entry: in the repo, sha256 as registered, metrics from its report."""
    monkeypatch.delenv("HOI_ZOO_REGISTRY", raising=False)
    from hoi_controller.policy import load_policy

    item = zoo.entry("demo-tiny")
    assert zoo.verify("demo-tiny").stat().st_size == item["bytes"] < 10_000_000
    policy = load_policy("demo-tiny")
    assert policy.source == "demo-tiny" and policy.sha256 == item["sha256"]
    assert policy.config.model.d_model == item["config"]["model"]["d_model"]
    assert item["metrics"]["gt"]["suc"] == 100.0 and item["metrics"]["gt"]["pen"] == 0.0
    assert item["eval"]["split"] == "test" and item["eval"]["clips"] > 0
    assert item["trained"]["stores"][0]["test"] >= 3  # trained on a store that holds a test split out


def _weights_with_meta(path, state, config: dict, trained: str = "{}"):
    """A safetensors file written directly (not through write_weights, which only writes valid configs)."""
    from safetensors.torch import save_file

    from mob_builder.canonical.features import FEATURE_LAYOUT_VERSION

    save_file({k: v.contiguous() for k, v in state.items()}, str(path),
              metadata={"format": "hoi-controller-weights-1", "config": json.dumps(config),
                        "feature_layout_version": str(FEATURE_LAYOUT_VERSION), "trained": trained})
    return path


def test_an_oversized_or_misfitting_model_config_is_refused_before_building(weights_file, tmp_path, monkeypatch):
    from hoi_controller import model as model_module
    from hoi_controller.policy import PolicyError, load_policy

    weights = read_weights(weights_file)
    config = weights.config.to_dict()
    huge = json.loads(json.dumps(config))
    huge["model"].update(d_model=32768, ff=32768, encoder_layers=64, decoder_layers=64, noise_dim=32768)
    bomb = _weights_with_meta(tmp_path / "bomb.safetensors", {"w": torch.zeros(1)}, huge)
    with pytest.raises(WeightsError, match=r"bomb\.safetensors.*d_model must be <= 4096"):
        read_weights(bomb)
    # within the bounds but not what the file holds: refused from shapes alone, no network built
    wide = json.loads(json.dumps(config))
    wide["model"].update(d_model=1024, ff=4096, noise_dim=1024, encoder_layers=8)
    misfit = _weights_with_meta(tmp_path / "misfit.safetensors", weights.state, wide)
    built = []
    real_init = model_module.Controller.__init__

    def counting_init(self, *args, **kwargs):
        built.append(torch.empty(0).device.type)  # the default device the network is built on
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(model_module.Controller, "__init__", counting_init)
    with pytest.raises(PolicyError, match=r"misfit\.safetensors: .*wrong shape.*from the config"):
        load_policy(misfit)
    assert "cpu" not in built


def test_weights_metadata_must_be_json_objects(weights_file, tmp_path):
    weights = read_weights(weights_file)
    odd = _weights_with_meta(tmp_path / "odd.safetensors", weights.state, weights.config.to_dict(), trained="[1]")
    with pytest.raises(WeightsError, match=r"odd\.safetensors: weights metadata 'trained' must be a JSON object"):
        read_weights(odd)
    odd = _weights_with_meta(tmp_path / "odd2.safetensors", weights.state, [1])
    with pytest.raises(WeightsError, match=r"odd2\.safetensors: weights metadata 'config' must be a JSON object"):
        read_weights(odd)


@pytest.mark.parametrize("field, value", [("name", "../../x"), ("file", "../../etc/passwd"),
                                          ("file", "weights/../../x"), ("sha256", None), ("bytes", "12")])
def test_registry_entries_are_validated(private_zoo, field, value):
    item = {"file": "weights/t.safetensors", "sha256": "ab" * 32, "bytes": 10, "url": None}
    name = value if field == "name" else "t"
    if field != "name":
        if value is None:
            del item[field]
        else:
            item[field] = value
    private_zoo.write_text(json.dumps({"format": 1, "models": {name: item}}))
    with pytest.raises(zoo.ZooError, match=rf"registry\.json: entry .*{field if field != 'name' else 'name'}"):
        zoo.entry(name)


def test_an_incomplete_http_read_is_a_zoo_error(private_zoo, weights_file, tmp_path, monkeypatch):
    import http.client
    import urllib.request

    item = zoo.register(weights_file, report_for(weights_file, tmp_path / "report"), "t5")
    (private_zoo.parent / item["file"]).unlink()
    registry = json.loads(private_zoo.read_text())
    registry["models"]["t5"]["url"] = "https://example.invalid/t5.safetensors"
    private_zoo.write_text(json.dumps(registry))

    class Broken:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def read(self, n):
            raise http.client.IncompleteRead(b"abc", 10)

    monkeypatch.setattr(urllib.request, "urlopen", lambda url, timeout: Broken())
    with pytest.raises(zoo.ZooError, match="download of t5 failed.*IncompleteRead"):
        zoo.download("t5", progress=False)
    assert not list((tmp_path / "cache").iterdir())


def test_a_checkpoint_whose_config_misfits_its_tensors_is_refused_before_building(tmp_path, monkeypatch):
    from hoi_controller import model as model_module
    from hoi_controller.policy import PolicyError, load_policy
    from hoi_controller.train import CHECKPOINT_VERSION
    from mob_builder.canonical.features import FEATURE_LAYOUT_VERSION

    config = PRESETS["tiny"].to_dict()
    config["model"].update(d_model=1024, ff=4096, noise_dim=1024, encoder_layers=8)
    path = tmp_path / "misfit.pt"
    torch.save({"checkpoint_version": CHECKPOINT_VERSION, "step": 0,
                "model": Controller(PRESETS["tiny"].model).state_dict(), "optimizer": {}, "scheduler": {},
                "loader": {}, "rng": {}, "config": config, "feature_layout_version": FEATURE_LAYOUT_VERSION,
                "stats": None}, path)
    built = []
    real_init = model_module.Controller.__init__

    def counting_init(self, *args, **kwargs):
        built.append(torch.empty(0).device.type)
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(model_module.Controller, "__init__", counting_init)
    with pytest.raises(PolicyError, match=r"misfit\.pt: .*wrong shape.*from the config"):
        load_policy(path)
    assert "cpu" not in built


# --- ablations: entries that say which part of another entry's model they switch off ------------


def _no_occupancy_weights(path):
    from hoi_controller.config import load_config

    config = load_config(None, ["model.use_occupancy=false"], preset="tiny")
    torch.manual_seed(1)
    return write_weights(path, Controller(config.model).state_dict(), config)


def test_ablation_entries_are_registered_listed_and_validated(private_zoo, weights_file, tmp_path):
    runner = CliRunner()
    zoo.register(weights_file, report_for(weights_file, tmp_path / "r-main"), "main")
    blind = _no_occupancy_weights(tmp_path / "blind.safetensors")
    report = report_for(blind, tmp_path / "r-blind")
    before = private_zoo.read_text()
    # mislabelled: these weights keep field regulation on; refused naming the key, nothing written
    refused = runner.invoke(app, ["register", str(blind), "--eval", str(report), "--name", "blind",
                                  "--ablation-of", "main", "--ablation", "w/o FR"])
    assert refused.exit_code == 1 and "model.field_regulation false, got true" in " ".join(refused.output.split())
    with pytest.raises(zoo.ZooError, match=r"'ablation' must be one of .*'w/o occupancy'.*got 'w/o legs'"):
        zoo.register(blind, report, "blind", ablation_of="main", ablation="w/o legs")
    with pytest.raises(zoo.ZooError, match=r"'ablation_of' must name another model of the zoo, got 'nope'"):
        zoo.register(blind, report, "blind", ablation_of="nope", ablation="w/o occupancy")
    with pytest.raises(zoo.ZooError, match="'ablation_of' and 'ablation' go together"):
        zoo.register(blind, report, "blind", ablation_of="main")
    assert private_zoo.read_text() == before and not (private_zoo.parent / "weights/blind.safetensors").exists()

    result = runner.invoke(app, ["register", str(blind), "--eval", str(report), "--name", "blind",
                                 "--ablation-of", "main", "--ablation", "w/o occupancy"])
    assert result.exit_code == 0, result.output
    assert zoo.ablations_of("main") == [("w/o occupancy", "blind")] and zoo.ablations_of("blind") == []
    assert json.loads(runner.invoke(app, ["show", "main"]).output)["ablations"] == {"w/o occupancy": "blind"}
    assert "(w/o occupancy of main)" in runner.invoke(app, ["list"]).output

    # a hand-edited entry whose config is not the ablation it claims: refused when the registry is read
    registry = json.loads(private_zoo.read_text())
    registry["models"]["blind"]["config"]["model"]["use_occupancy"] = True
    private_zoo.write_text(json.dumps(registry))
    with pytest.raises(zoo.ZooError, match=r"entry 'blind': ablation 'w/o occupancy' needs config "
                                           r"model\.use_occupancy false, got true"):
        zoo.entry("main")
    registry["models"]["blind"]["config"]["model"]["use_occupancy"] = False
    registry["models"]["blind"]["ablation"] = ["w/o occupancy"]  # not a label at all: an error, not a crash
    private_zoo.write_text(json.dumps(registry))
    with pytest.raises(zoo.ZooError, match=r"field 'ablation' must be one of"):
        zoo.names()
    registry["models"]["blind"]["ablation"] = "w/o occupancy"
    registry["models"]["main"]["config"]["model"]["use_occupancy"] = False  # the target has none to remove
    private_zoo.write_text(json.dumps(registry))
    with pytest.raises(zoo.ZooError, match=r"needs 'main''s config model\.use_occupancy true, got false"):
        zoo.names()
