"""Rollout throughput: the batched engine against a naive per-agent loop, same run.

Run: ``python bench/rollout.py [--config paper|tiny] [--device auto] [--agents 1,64,1024]``.
A freshly initialised controller of the config (weights do not change the cost; noise on,
field regulation on) drives N agents through an 8 x 8 m room at 4 cm with pillars, each on
its own waypoint route. One step is :meth:`RolloutEngine.step` for all N agents (canonical
occupancy, network, field regulation, advance, goals, penetration); the table splits its time
into occupancy, network, field and the rest. The baseline steps the same agents one at a
time (one single-agent engine each, a Python loop), as a caller without batching would.
Real time is 10 steps a second for every agent. On CUDA it adds N = 10,000. With
``--precision int8`` (CPU) the controller's linear layers are int8 (:mod:`hoi_controller.quantize`)
and each row also times the float32 controller on the same agents (step and network), with the ratios.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hoi_controller.config import load_config
from hoi_controller.model import SPARSE_EMBED_WIDTH, Controller
from hoi_controller.policy import Policy
from hoi_controller.rollout import RolloutEngine, standing_start
from mob_builder.canonical.features import GOAL_PARTS, GOAL_WIDTH, HISTORY_LAYOUT, STATE_LAYOUT
from mob_builder.canonical.occupancy import NUM_CELLS
from mob_builder.grid import VoxelGrid
from mob_builder.scene import StaticScene

UNIT = 0.04
SIZE = 8.0


def bench_scene() -> StaticScene:
    """8 x 8 x 2.4 m, floor solid below z = 0, a 4 x 4 lattice of 0.4 m pillars."""
    n, nz = round(SIZE / UNIT), round(2.4 / UNIT)
    ticks = -SIZE / 2 + (np.arange(n) + 0.5) * UNIT
    x, y = np.meshgrid(ticks, ticks, indexing="ij")
    z = -2 * UNIT + (np.arange(nz) + 0.5) * UNIT
    pillars = np.zeros((n, n), bool)
    for cx in (-3.0, -1.0, 1.0, 3.0):
        for cy in (-3.0, -1.0, 1.0, 3.0):
            pillars |= (np.abs(x - cx) < 0.2) & (np.abs(y - cy) < 0.2)
    volume = pillars[:, :, None] | (z < 0)[None, None, :]
    return StaticScene(volume, VoxelGrid((-SIZE / 2, -SIZE / 2, -2 * UNIT), UNIT, volume.shape), "bench room")


def starts(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` free standing positions (between the pillars) and headings."""
    lanes = np.array([-2.0, 0.0, 2.0])
    xy = np.stack([rng.choice(lanes, n) + rng.uniform(-0.3, 0.3, n), rng.uniform(-3.5, 3.5, n)], axis=1)
    return np.concatenate([xy, np.zeros((n, 1))], axis=1), rng.uniform(-np.pi, np.pi, n)


def engine_for(policy: Policy, scene, positions, headings, device) -> RolloutEngine:
    engine = RolloutEngine(policy, device=device, seed=0, noise_scale=1.0, field_regulation=True)
    ids = engine.add_agents(standing_start(positions, headings), scene)
    for agent, p in zip(ids.tolist(), positions):
        engine.set_waypoints([agent], [[p[0], -p[1], 0.0], [p[0] + 0.5, p[1], 0.0]])
    return engine


def time_batched(engine: RolloutEngine, steps: int) -> tuple[float, dict[str, float]]:
    engine.step()  # warm-up: prepared volumes, allocator
    totals = {"occupancy": 0.0, "network": 0.0, "field": 0.0, "other": 0.0}
    start = time.perf_counter()
    for _ in range(steps):
        for key, value in engine.step().timing.items():
            totals[key] += value
    return (time.perf_counter() - start) / steps, {k: v / steps for k, v in totals.items()}


def time_naive(policy: Policy, scene, positions, headings, device, steps: int) -> float:
    """Seconds per step of all agents, stepped one by one (one engine each)."""
    engines = [engine_for(policy, scene, positions[i:i + 1], headings[i:i + 1], device) for i in range(len(positions))]
    for e in engines:
        e.step()
    start = time.perf_counter()
    for _ in range(steps):
        for e in engines:
            e.step()
    return (time.perf_counter() - start) / steps


def network_flops(controller: Controller, device) -> float:
    """Floating-point operations of one agent-step of the network (torch's FLOP counter, batch 8)."""
    from torch.utils.flop_counter import FlopCounterMode

    n = 8
    args = (torch.zeros(n, STATE_LAYOUT.width, device=device), torch.zeros(n, HISTORY_LAYOUT.width, device=device),
            torch.zeros(n, GOAL_WIDTH, device=device), torch.ones(n, GOAL_PARTS, dtype=torch.bool, device=device),
            torch.zeros(n, NUM_CELLS, dtype=torch.bool, device=device), torch.ones(n, dtype=torch.bool, device=device),
            torch.zeros(n, controller.config.noise_dim, device=device))
    with FlopCounterMode(display=False) as counter:  # dense path: the counter needs autograd on
        controller(*args)
    return counter.get_total_flops() / n


def matmul_rate(device, size: int = 2048, repeats: int = 8) -> float:
    """FLOP/s of a float32 ``size``-cubed matrix product on ``device``: the arithmetic ceiling."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    return 2 * size**3 * repeats / (time.perf_counter() - start)


def read_rate(device, megabytes: int = 512) -> float:
    """Bytes/s of summing a ``megabytes`` float32 tensor on ``device`` (memory streaming rate)."""
    data = torch.ones(megabytes * 2**18, device=device)
    data.sum()
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(4):
        data.sum()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return 4 * data.numel() * 4 / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="paper", choices=["paper", "tiny"])
    parser.add_argument("--device", default="auto")
    parser.add_argument("--agents", default="")
    parser.add_argument("--naive-max", type=int, default=64, help="largest N also run as a per-agent loop")
    parser.add_argument("--precision", default="float32", choices=["float32", "int8"],
                        help="int8: quantized linear layers (CPU), float32 timed alongside")
    args = parser.parse_args()
    cuda = torch.cuda.is_available() and args.precision == "float32"  # int8 runs on the CPU
    device = torch.device(("cuda" if cuda else "cpu") if args.device == "auto" else args.device)
    if args.precision == "int8" and device.type != "cpu":
        parser.error("--precision int8 runs on the CPU")
    sizes = [int(v) for v in args.agents.split(",") if v] or ([1, 64, 1024] + ([10_000] if device.type == "cuda" else []))
    config = load_config(None, [], preset=args.config)
    torch.manual_seed(0)
    controller = Controller(config.model).to(device).eval()
    policy = Policy(controller=controller, config=config, source=f"random {args.config} init", sha256="")
    float32 = None
    if args.precision == "int8":
        from hoi_controller.quantize import int8_controller

        float32, policy = policy, Policy(controller=int8_controller(controller), config=config,
                                         source=policy.source, sha256="", precision="int8")
    scene = bench_scene()
    rng = np.random.default_rng(0)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"rollout step, config {args.config} ({controller.num_parameters() / 1e6:.1f} M parameters), noise on, "
          f"field regulation on, {args.precision}, {name}")
    extra = " float32 ms/step | float32 / int8 | float32 network ms | network float32 / int8 |" if float32 else ""
    print("| N | ms/step | agent-steps/s | x real time | occupancy ms | network ms | field ms | other ms | "
          "naive loop agent-steps/s | batched / naive |" + extra)
    print("|---|---|---|---|---|---|---|---|---|---|" + ("---|---|---|---|" if float32 else ""))
    for n in sizes:
        positions, headings = starts(n, rng)
        steps = max(2, min(20, 2000 // n))
        seconds, split = time_batched(engine_for(policy, scene, positions, headings, device), steps)
        rate = n / seconds
        naive = ""
        ratio = ""
        if n <= args.naive_max:
            naive_rate = n / time_naive(policy, scene, positions, headings, device, max(1, min(5, 200 // n)))
            naive, ratio = f"{naive_rate:,.0f}", f"{rate / naive_rate:.1f}x"
        if float32:
            base, base_split = time_batched(engine_for(float32, scene, positions, headings, device), steps)
            extra = (f" {base * 1e3:.1f} | {base / seconds:.2f}x | {base_split['network'] * 1e3:.1f} | "
                     f"{base_split['network'] / split['network']:.2f}x |")
        print(f"| {n:,} | {seconds * 1e3:.1f} | {rate:,.0f} | {rate / (10 * n):.2f} | {split['occupancy'] * 1e3:.1f} | "
              f"{split['network'] * 1e3:.1f} | {split['field'] * 1e3:.1f} | {split['other'] * 1e3:.1f} | "
              f"{naive or 'not run'} | {ratio or '-'} |" + extra)
    flops, rate = network_flops(controller, device), matmul_rate(device)
    print(f"network: {flops / 1e6:.1f} MFLOP per agent-step; this device's float32 matrix product runs at "
          f"{rate / 1e9:.1f} GFLOP/s, so the network alone keeps at most {rate / (10 * flops):,.0f} agents at "
          f"10 Hz (arithmetic ceiling, before occupancy, field and the rest)")
    sparse = device.type == "cpu" and controller.config.d_model >= SPARSE_EMBED_WIDTH  # batch 1 reads a few columns
    dense = sum(p.numel() * p.element_size() for name, p in controller.named_parameters()
                if not (sparse and name.startswith("occupancy_embed.")))
    stream = read_rate(device)
    print(f"batch 1: the {'float32 ' if float32 else ''}network reads {dense / 1e6:.0f} MB of weights every step "
          f"({'besides the sparsely read' if sparse else 'with the'} occupancy embedding); at this device's "
          f"{stream / 1e9:.1f} GB/s streaming rate that alone takes {dense / stream * 1e3:.1f} ms")
    print("goals: batch-1 step under 10 ms on CPU; 64 agents in real time (x real time >= 1) on 2 CPU cores; "
          "10,000 agents in real time on one GPU")


if __name__ == "__main__":
    main()
