"""Int8 inference (``hoi_controller.quantize``): the same controller within a few per cent, at
every batch size the engine uses, loadable by name through ``load_policy(precision=...)``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from hoi_controller.config import load_config
from hoi_controller.model import SPARSE_EMBED_ROWS, SPARSE_EMBED_WIDTH, Controller
from hoi_controller.policy import PolicyError, load_policy
from hoi_controller.quantize import int8_controller, is_int8
from hoi_controller.rollout import RolloutEngine, standing_start
from mob_builder.canonical.occupancy import NUM_CELLS
from tests.test_rollout import room, save_policy


def inputs(b: int, noise_dim: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return dict(x=torch.randn(b, 269, generator=g), h=torch.randn(b, 37, generator=g),
                goal=torch.randn(b, 15, generator=g), occupancy=torch.rand(b, NUM_CELLS, generator=g) < 0.12,
                noise=torch.randn(b, noise_dim, generator=g))


@pytest.mark.parametrize("rows", [1, SPARSE_EMBED_ROWS + 1])
def test_int8_controller_is_the_float_one_within_a_few_percent(rows):
    # d = SPARSE_EMBED_WIDTH: one row takes the float model's sparse occupancy embedding, which
    # reads weight columns an int8 layer does not have; nine rows take the dense product
    config = load_config(None, [f"model.d_model={SPARSE_EMBED_WIDTH}", "model.heads=4", "model.ff=512",
                                f"model.noise_dim={SPARSE_EMBED_WIDTH}"], preset="tiny")
    torch.manual_seed(0)
    float32 = Controller(config.model).eval()
    int8 = int8_controller(float32)
    assert is_int8(int8) and not is_int8(float32)
    assert isinstance(float32.encoder.layers[0].linear1, nn.Linear)  # the original is left as it was
    assert not isinstance(int8.encoder.layers[0].linear1, nn.Linear)
    batch = inputs(rows, config.model.noise_dim)
    with torch.inference_mode():
        y32, y8 = float32(**batch), int8(**batch)
        again = int8(**batch)
        other = float32(**dict(batch, noise=torch.randn_like(batch["noise"])))
    assert y8.shape == y32.shape == (rows, 284) and torch.isfinite(y8).all()
    assert torch.equal(y8, again)  # deterministic for the same inputs
    error = float((y8 - y32).norm() / y32.norm())
    assert 1e-4 < error < 0.02, error  # quantized (not the float path), and close
    # the controller's own noise moves its output far more than quantization does
    assert error < 0.5 * float((other - y32).norm() / y32.norm())


def test_one_agents_extreme_inputs_barely_move_the_others():
    """One activation scale serves the whole batch (every session's agents in hoi-serve): only
    layers whose inputs are bounded (0/1 cells, layer-norm outputs) are int8, so a goal 10 km
    away in one row changes the other rows by no more than int8 itself does."""
    config = load_config(None, [], preset="tiny")
    torch.manual_seed(0)
    float32 = Controller(config.model).eval()
    int8 = int8_controller(float32)
    batch = inputs(8, config.model.noise_dim, seed=1)
    far = dict(batch, goal=batch["goal"].clone(), x=batch["x"].clone())
    far["goal"][0], far["x"][0] = 1e4, 1e3
    with torch.inference_mode():
        y32, y8, y8_far = float32(**batch), int8(**batch), int8(**far)
    rest = slice(1, None)
    quantization = float((y8[rest] - y32[rest]).norm() / y32[rest].norm())
    coupling = float((y8_far[rest] - y8[rest]).norm() / y8[rest].norm())
    assert coupling < 3 * quantization < 0.05, (coupling, quantization)  # every linear layer int8: 0.65


def test_hoi_serve_serves_the_int8_policy(demo_store, tmp_path):
    from hoi_controller.data import load_stats
    from hoi_controller.serve.cli import build_server

    path = save_policy(tmp_path / "tiny.pt", load_stats([str(demo_store)]))
    app = build_server(str(path), precision="int8")
    engine = app.state.manager.ticker.backend.make_engine()
    assert engine.policy.precision == "int8" and is_int8(engine.policy.controller)
    assert not is_int8(build_server(str(path)).state.manager.ticker.backend.make_engine().policy.controller)


def test_load_policy_int8_runs_the_engine_and_refuses_what_it_cannot_do(demo_store, tmp_path):
    from hoi_controller.data import load_stats

    path = save_policy(tmp_path / "tiny.pt", load_stats([str(demo_store)]))
    float32, int8 = load_policy(path), load_policy(path, precision="int8")
    assert int8.precision == "int8" and is_int8(int8.controller) and float32.precision == "float32"
    runs = {}
    for name, policy in (("float32", float32), ("int8", int8)):
        engine = RolloutEngine(policy, seed=3)
        ids = engine.add_agents(standing_start(np.array([[0.0, 0.0, 0.0], [0.5, -0.4, 0.0]]), np.zeros(2)), room())
        engine.set_goal(ids, torch.tensor([[[1.2, 0.8, 0.9]] * 5] * 2), torch.tensor([[True] + [False] * 4] * 2))
        runs[name] = [engine.step().numpy().trans for _ in range(5)]
    drift = np.abs(np.stack(runs["int8"]) - np.stack(runs["float32"])).max()
    assert 0 < drift < 0.05  # metres after half a second, same seed: close, and not the same computation
    with pytest.raises(PolicyError, match="precision 'int4' is not one of float32, int8"):
        load_policy(path, precision="int4")
    for device in ("cuda", "gpu"):  # refused before any device is made (a bad name included)
        with pytest.raises(PolicyError, match=f"precision int8 runs on the CPU, not on {device}"):
            load_policy(path, device=device, precision="int8")
