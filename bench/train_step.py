"""Training-step throughput at batch 256, both update rules: eager against the fastest mode available, same run.

Run: ``python bench/train_step.py [--store S] [--config paper|tiny|authors] [--steps N] [--device auto]``.
One step is what ``hoi-train`` does per iteration (``hoi_controller.train.train_iteration``): a
K = 4 scheduled-sampling rollout over a batch from the streaming loader (occupancy re-sampled at
predicted states, field regulation, every loss term) with its Adam updates: K of them under the
authors' rule (``train.update_every_rollout_step``, the default), one on the averaged loss
otherwise. The table gives steps/s (iterations) and updates/s of each rule and mode; the
baseline is eager fp32 with one update per batch. Batches are drawn once and reused, so the
loader is not timed here (``bench/loader.py`` measures it). Modes: eager fp32; on CUDA also bf16
autocast and ``torch.compile`` of the network; on CPU, ``torch.compile`` (inductor) of the
network. Without ``--store`` it builds a small demo store in a temporary folder.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import tempfile
import time
from pathlib import Path

import torch

from hoi_controller.config import load_config
from hoi_controller.data import WindowDataset, load_stats
from hoi_controller.model import Controller
from hoi_controller.train import Rollout, make_optimizer, to_device, train_iteration


def demo_store(folder: Path) -> Path:
    from mob_builder.demo import write_demo_corpus
    from pipeline.ingest import ingest
    from pipeline.windows import build_windows

    write_demo_corpus(folder / "demo", n=8, seed=0)
    ingest(folder / "demo", folder / "mob.zarr", "amass", workers=2, progress=False, mirror=True)
    build_windows(str(folder / "mob.zarr"), workers=2, progress=False)
    return folder / "mob.zarr"


def time_mode(config, stats, batches, device, steps: int, autocast: bool, compile_net: bool) -> tuple[float, float]:
    """(steps per second, updates per second) of one mode (after two warm-up steps)."""
    torch.manual_seed(0)
    model = Controller(config.model, stats).to(device)
    if compile_net:
        model.forward = torch.compile(model.forward)
    rollout = Rollout(model, config)
    optimizer = make_optimizer(model, config)
    generator = torch.Generator().manual_seed(0)
    context = torch.autocast(device.type, dtype=torch.bfloat16) if autocast else contextlib.nullcontext()

    def step(batch) -> int:
        return train_iteration(rollout, model, optimizer, batch, config, 0.8, generator, context)["updates"]

    for batch in batches[:2]:
        step(batch)
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    updates = sum(step(batches[i % len(batches)]) for i in range(steps))
    if device.type == "cuda":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    return steps / seconds, updates / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path)
    parser.add_argument("--config", default="paper", choices=["paper", "tiny", "authors"])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args()
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    store = args.store or demo_store(Path(tempfile.mkdtemp(prefix="mob-train-bench-")))
    config = load_config(None, [f"train.batch_size={args.batch_size}"], preset=args.config)
    stats = load_stats([str(store)])
    dataset = WindowDataset([str(store)], batch_size=args.batch_size, buffer_size=max(4 * args.batch_size, 2048),
                            drop_last=True, seed=0)
    batches = []
    for batch in dataset:
        batches.append(to_device(batch, device))
        if len(batches) == 4:
            break
    modes = [("eager fp32", False, False)]
    if device.type == "cuda":
        modes += [("bf16 autocast", True, False), ("bf16 autocast + torch.compile", True, True)]
    else:
        modes += [("torch.compile (inductor)", False, True)]
    rules = [("one per batch", False), ("one per rollout step", True)]
    rows = []
    for name, autocast, compile_net in modes:
        for rule, every_step in rules:
            run = dataclasses.replace(config, train=dataclasses.replace(config.train, update_every_rollout_step=every_step))
            try:
                rate, updates = time_mode(run, stats, batches, device, args.steps, autocast, compile_net)
            except Exception as exc:  # a mode this machine cannot run is reported, not hidden
                name = f"{name} (failed: {type(exc).__name__}: {str(exc).splitlines()[0][:40]})"
                rate = updates = float("nan")
            rows.append((name, rule, rate, updates))
    params = Controller(config.model).num_parameters()
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"training step, config {args.config} ({params / 1e6:.1f} M parameters), batch {args.batch_size}, "
          f"K = {config.train.rollout_steps} rollout steps, {device_name}")
    print(f"| {'mode':<44} | {'updates':<20} | {'steps/s':>8} | {'updates/s':>9} | {'vs baseline':>11} | "
          f"{'75k iterations':>15} |")
    print(f"|{'-' * 46}|{'-' * 22}|{'-' * 10}|{'-' * 11}|{'-' * 13}|{'-' * 17}|")
    base = rows[0][2]
    for name, rule, rate, updates in rows:
        hours = 75_000 / rate / 3600 if rate == rate else float("nan")
        print(f"| {name:<44} | {rule:<20} | {rate:>8.3f} | {updates:>9.3f} | {rate / base:>10.2f}x | {hours:>13.1f} h |")
    best = max((r for r in rows if r[2] == r[2]), key=lambda r: r[2])
    print(f"fastest: {best[0]}, {best[1]}, {best[2] / base:.2f}x the eager one-update baseline in steps/s; paper: about "
          "3.5 steps/s on one Titan Xp, goal: over 40 steps/s on one H100")


if __name__ == "__main__":
    main()
