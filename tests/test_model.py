"""The controller network (hoi_controller.model) and its configuration (hoi_controller.config)."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import torch

from hoi_controller.config import (
    PRESETS,
    Config,
    ConfigError,
    LossConfig,
    ModelConfig,
    TrainConfig,
    load_config,
)
from hoi_controller.field import shift_basis
from hoi_controller.losses import reconstruction_terms
from hoi_controller.model import Controller, Normalizer
from mob_builder.canonical.features import HISTORY_LAYOUT, STATE_LAYOUT, TARGET_LAYOUT
from mob_builder.canonical.volumes import SceneVolumes

TINY = PRESETS["tiny"].model


def batch(b: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return {
        "x": torch.randn(b, STATE_LAYOUT.width, generator=gen),
        "h": torch.randn(b, HISTORY_LAYOUT.width, generator=gen),
        "goal": torch.randn(b, 15, generator=gen),
        "goal_mask": torch.rand(b, 5, generator=gen) < 0.5,
        "occupancy": torch.rand(b, 15625, generator=gen) < 0.3,
        "occupancy_mask": torch.ones(b, dtype=torch.bool),  # True = given (loader convention)
        "noise": torch.randn(b, TINY.noise_dim, generator=gen),
    }


def model(config: ModelConfig = TINY, seed: int = 0) -> Controller:
    torch.manual_seed(seed)
    return Controller(config).eval()


# --- config -----------------------------------------------------------------------------------


def test_presets_hold_the_paper_setting_and_a_tiny_one():
    paper = PRESETS["paper"]
    m = paper.model
    assert (m.d_model, m.heads, m.encoder_layers, m.decoder_layers, m.ff) == (512, 8, 2, 1, 2048)
    assert paper.model.noise_dim == 512 and paper.model.occupancy_tokens == 1
    assert (paper.loss.penetration_weight, paper.loss.field_weight) == (2.0, 1.0)
    t = paper.train
    assert (t.batch_size, t.iterations, t.lr, t.lr_min, t.rollout_steps) == (256, 75_000, 1e-4, 1e-6, 4)
    assert t.restart_iterations == 5_000 and t.restart_mult == 2
    assert t.sampling_probability(0) == 0 and t.sampling_probability(15 * 500) == pytest.approx(0.4)
    assert t.sampling_probability(10**6) == pytest.approx(0.8)
    assert PRESETS["tiny"].model.d_model == 64 and PRESETS["tiny"].model.heads == 2


def test_yaml_and_overrides_resolve_in_order(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("preset: tiny\nmodel:\n  occupancy_tokens: 125\ntrain:\n  lr: 1e-4\n  iterations: 300\n")
    config = load_config(path, ["train.iterations=400", "field_regulation=false", "loss.field_weight=0"])
    assert config.model.d_model == 64 and config.model.occupancy_tokens == 125  # preset, then file
    assert config.train.lr == 1e-4 and isinstance(config.train.lr, float)  # YAML's "1e-4" string -> float
    assert config.train.iterations == 400 and config.model.field_regulation is False
    assert config.loss.field_weight == 0.0 and isinstance(config.loss.field_weight, float)
    assert Config.from_dict(config.to_dict()) == config
    assert load_config().to_dict() == PRESETS["paper"].to_dict()


@pytest.mark.parametrize("overrides, message", [
    (["model.d_modl=64"], "model.d_modl"),
    (["nonsense=1"], "nonsense"),
    (["dropout=high"], "model.dropout"),
    (["train.iterations=1.5"], "train.iterations"),
    (["model.use_occupancy=1"], "model.use_occupancy"),
    (["model.d_model=100"], "model.heads"),
    (["model.occupancy_tokens=27"], "occupancy_tokens"),
    (["train.goal_keep_prob=1.5"], "train.goal_keep_prob"),
    (["iterations"], "key=value"),
])
def test_bad_keys_and_values_are_errors_naming_the_key(overrides, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        load_config(overrides=overrides)


def test_bad_yaml_sections_and_presets(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("modle:\n  d_model: 64\n")
    with pytest.raises(ConfigError, match="modle"):
        load_config(path)
    with pytest.raises(ConfigError, match="huge"):
        load_config(preset="huge")
    with pytest.raises(ConfigError, match="model.ff"):
        Config.from_dict({"model": {"ff": "wide"}})
    assert dataclasses.is_dataclass(LossConfig()) and TrainConfig().optimizer == "adam"


# --- model ------------------------------------------------------------------------------------


@pytest.mark.parametrize("config", [TINY, dataclasses.replace(TINY, occupancy_tokens=125),
                                    dataclasses.replace(TINY, use_occupancy=False)], ids=["1tok", "125tok", "noocc"])
def test_shapes(config):
    net, data = model(config), batch()
    y = net(**data)
    assert y.shape == (4, TARGET_LAYOUT.width) and y.dtype == torch.float32 and torch.isfinite(y).all()
    assert net(data["x"], data["h"], data["goal"]).shape == (4, 284)  # every control signal optional


def test_parameter_counts():
    paper, tiny = Controller(PRESETS["paper"].model), Controller(TINY)
    patches = Controller(dataclasses.replace(PRESETS["paper"].model, occupancy_tokens=125))
    counts = {"paper": paper.num_parameters(), "paper_125_tokens": patches.num_parameters(),
              "tiny": tiny.num_parameters()}
    print("\nparameters: " + ", ".join(f"{k} {v:,} ({v / 1e6:.2f} M)" for k, v in counts.items()))
    # paper: 8.0 M occupancy embedding (15,625 x 512) + 6.3 M encoder + 3.2 M decoder + embeddings/head
    assert 17.5e6 < counts["paper"] < 18.5e6
    assert 9.5e6 < counts["paper_125_tokens"] < 10.5e6
    assert 1.0e6 < counts["tiny"] < 1.3e6


@pytest.mark.parametrize("tokens", [1, 125])
def test_masked_goal_parts_do_not_influence_the_output(tokens):
    net, data = model(dataclasses.replace(TINY, occupancy_tokens=tokens)), batch()
    y = net(**data)
    masked = ~data["goal_mask"].repeat_interleave(3, 1)  # [B, 15]
    changed = dict(data, goal=torch.where(masked, data["goal"] + 9.0, data["goal"]))
    assert torch.equal(net(**changed), y)  # bitwise
    nan = dict(data, goal=torch.where(masked, float("nan"), data["goal"]))
    assert torch.equal(net(**nan), y)
    visible = dict(data, goal=torch.where(masked, data["goal"], data["goal"] + 1))
    assert not torch.allclose(net(**visible), y)
    all_given = dict(data, goal_mask=torch.ones_like(data["goal_mask"]))
    assert not torch.allclose(net(**all_given), y)  # the mask itself is seen


@pytest.mark.parametrize("tokens", [1, 125])
def test_masked_occupancy_does_not_influence_the_output(tokens):
    net, data = model(dataclasses.replace(TINY, occupancy_tokens=tokens)), batch()
    data["occupancy_mask"] = torch.tensor([False, True, False, True])  # rows 0 and 2 masked
    y = net(**data)
    other = batch(seed=1)["occupancy"]
    mixed = torch.where(data["occupancy_mask"][:, None], data["occupancy"], other)
    assert torch.equal(net(**dict(data, occupancy=mixed)), y)  # masked rows: values ignored
    assert torch.equal(net(**dict(data, occupancy=None, occupancy_mask=None))[[0, 2]], y[[0, 2]])
    unmasked = net(**dict(data, occupancy=other))
    assert not torch.allclose(unmasked[[1, 3]], y[[1, 3]])  # visible rows do use it


def test_noise_changes_the_output_and_a_generator_reproduces_it():
    net, data = model(), batch()
    data.pop("noise")
    a = net(**data, generator=torch.Generator().manual_seed(5))
    b = net(**data, generator=torch.Generator().manual_seed(5))
    c = net(**data, generator=torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.allclose(a, c)
    noise = torch.randn(4, TINY.noise_dim, generator=torch.Generator().manual_seed(5))
    assert torch.equal(net(**data, noise=noise), a)


def box_room(b: int):
    """Scene volumes of a 0.6 m x 0.6 m room (4 cm voxels) around the world origin, frames of b steps at its centre."""
    unit, origin = 0.04, np.array([-1.0, -1.0, -0.04])
    centres = [origin[a] + (np.arange(n) + 0.5) * unit for a, n in enumerate((50, 50, 40))]
    x, y, _ = np.meshgrid(*centres, indexing="ij")
    volumes = SceneVolumes.from_dense([(np.abs(x) > 0.3) | (np.abs(y) > 0.3)], [origin], [unit])
    frame = torch.tensor([[0.0, 0.0, math.pi / 2, 0.9]]).expand(b, -1)  # canonical axes = world axes
    return frame, volumes, torch.zeros(b, dtype=torch.int64)


def test_predict_applies_field_regulation_to_the_root_motion_only():
    stats = {f"{n}_{s}": torch.ones(w) * (0.0 if s == "mean" else 0.5)
             for n, w in (("x", 269), ("h", 37), ("y", 284)) for s in ("mean", "std")}
    net = Controller(TINY, stats).eval()
    data = batch(8)
    x = torch.zeros(8, STATE_LAYOUT.width)
    x[:, STATE_LAYOUT["root_position"].start + 2] = 0.9 / 0.5  # normalised root height 0.9 m
    data.update(x=x)
    frame, volumes, index = box_room(8)
    scene = {"frame": frame, "volumes": volumes, "volume_index": index}
    out = net.predict(**data, **scene)
    assert out.field is not None and (out.field.correction.abs().sum(-1) > 0).all()  # walls all around
    touched = shift_basis().abs().sum(-1) > 0
    assert torch.equal(out.y[:, ~touched], out.y_network[:, ~touched])
    torch.testing.assert_close(out.y - out.y_network, out.field.correction[:, :2] @ shift_basis().T / 0.5)
    masked = net.predict(**dict(data, occupancy_mask=torch.tensor([False, True] * 4)), **scene)
    assert torch.equal(masked.field.correction[0::2], torch.zeros(4, 3))  # masked occupancy: no field
    assert torch.equal(net.predict(**data).y, out.y_network) and net.predict(**data).field is None  # no volumes
    with pytest.raises(ValueError, match="frame and volume_index"):
        net.predict(**data, volumes=volumes)
    off = Controller(dataclasses.replace(TINY, field_regulation=False), stats).eval()
    off.load_state_dict(net.state_dict())
    plain = off.predict(**data, **scene)
    assert plain.field is None and torch.equal(plain.y, out.y_network)
    weak = Controller(dataclasses.replace(TINY, field_strength=0.0), stats).eval()
    weak.load_state_dict(net.state_dict())
    assert torch.equal(weak.predict(**data, **scene).field.correction, torch.zeros(8, 3))
    assert torch.equal(Normalizer(stats).y_std, net.normalizer.y_std)  # stats live in the state dict


def test_tiny_model_overfits_one_batch():
    torch.manual_seed(0)
    net = Controller(TINY).train()
    data = batch(8, seed=3)
    target = torch.randn(8, TARGET_LAYOUT.width, generator=torch.Generator().manual_seed(4))
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3)
    start, losses = time.perf_counter(), []
    for _ in range(200):
        terms = reconstruction_terms(net(**data), target)
        loss = terms["rotation"] + terms["other"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    print(f"\noverfit: loss {losses[0]:.3f} -> {losses[-1]:.4f} in 200 steps, {time.perf_counter() - start:.1f} s")
    assert losses[-1] < losses[0] / 10


@pytest.mark.parametrize("fraction", [0.0, 0.08, 0.5, 0.93, 1.0])
def test_inference_occupancy_embedding_equals_the_dense_product(fraction):
    """The CPU inference path (sum of the solid cells' weight columns, or all columns less the
    free cells') gives the layer's dense product, for sparse, full and mixed rows."""
    torch.manual_seed(0)
    config = load_config(None, ["model.d_model=256", "model.heads=2"], preset="tiny")
    model = Controller(config.model).eval()
    occupancy = torch.rand(6, 15625) < fraction
    occupancy[0] = False
    occupancy[1] = True
    with torch.no_grad():
        got = model._embed_cells(occupancy, torch.zeros(1))
        want = model.occupancy_embed(occupancy.float())
    assert hasattr(model, "_columns_cache")  # the sparse path ran
    assert torch.allclose(got, want, atol=1e-5, rtol=1e-5)


def test_inference_occupancy_embedding_follows_weight_updates():
    """Its cached weight columns are renewed after an optimizer step and after loading weights."""
    torch.manual_seed(0)
    model = Controller(load_config(None, ["model.d_model=256", "model.heads=2"], preset="tiny").model)
    occupancy = torch.rand(3, 15625) < 0.3
    with torch.no_grad():
        before = model._embed_cells(occupancy, torch.zeros(1))
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01)
    model.occupancy_embed(occupancy.float()).sum().backward()
    optimizer.step()
    with torch.no_grad():
        after = model._embed_cells(occupancy, torch.zeros(1))
        assert not torch.allclose(after, before)
        assert torch.allclose(after, model.occupancy_embed(occupancy.float()), atol=1e-5, rtol=1e-5)
        state = {k: v.clone() for k, v in model.state_dict().items()}
        state["occupancy_embed.weight"].mul_(-1.0)
        model.load_state_dict(state)
        assert torch.allclose(model._embed_cells(occupancy, torch.zeros(1)),
                              model.occupancy_embed(occupancy.float()), atol=1e-5, rtol=1e-5)
