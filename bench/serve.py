"""Agents served in real time at 10 Hz: the engine alone against the whole server, same run.

Run: ``python bench/serve.py [--config paper|tiny] [--agents 16,32,64,128] [--seconds 5]
[--agents-per-session 4] [--device auto]``.

For each agent count N: the baseline is ``RolloutEngine.step()`` called directly on N standing
agents with root goals (p50 / p99 ms over the run); then a real ``hoi-serve`` app on a loopback
port with N / agents-per-session WebSocket sessions receiving their frames for ``--seconds``
(:mod:`hoi_controller.serve.loadgen`'s clients, in a process of their own, as the soak test's):
the server's step latency p50 / p99 (the same engine call, plus the fan-out and the network),
missed ticks, and the frame rate the clients saw. N counts as served in real time when no tick
was missed and every session kept 10 Hz. The controller is freshly initialised (speed does not
depend on the weights); the scene is the ``floor`` preset. Goal (issue 15): 64 agents with the
paper config on this CPU, 10,000 on a GPU.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hoi_controller.config import load_config
from hoi_controller.data import load_stats
from hoi_controller.model import Controller
from hoi_controller.policy import Policy
from hoi_controller.rollout import RolloutEngine, standing_start
from hoi_controller.serve.app import create_app, serving_in_thread
from hoi_controller.serve.loadgen import LoadClients, positions
from hoi_controller.serve.scenes import SceneCatalog, floor_scene
from hoi_controller.serve.sessions import ServeLimits, SessionManager
from hoi_controller.serve.ticker import TICK_HZ, Backend, Ticker


def fresh_policy(config_name: str, store: Path, device: torch.device, precision: str = "float32") -> Policy:
    config = load_config(None, [], preset=config_name)
    torch.manual_seed(0)
    controller = Controller(config.model, load_stats([str(store)])).to(device).eval()
    if precision == "int8":
        from hoi_controller.quantize import int8_controller

        controller = int8_controller(controller)
    return Policy(controller=controller, config=config, source=f"fresh {config_name}", sha256="", precision=precision)


def engine_alone(policy: Policy, device, n: int, seconds: float) -> tuple[float, float]:
    """p50 / p99 ms of ``step()`` on ``n`` agents, called back to back for about ``seconds``."""
    engine = RolloutEngine(policy, device=device, seed=0)
    ids = engine.add_agents(standing_start(np.array(positions(n)), 0.0), floor_scene())
    mask = torch.zeros(n, 5, dtype=torch.bool)
    mask[:, 0] = True
    engine.set_goal(ids, torch.tensor([[[4.0, 4.0, 0.9]] * 5] * n), mask)
    engine.step()
    times, start = [], time.perf_counter()
    while time.perf_counter() - start < seconds or len(times) < 5:
        t = time.perf_counter()
        engine.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return float(np.percentile(times, 50) * 1e3), float(np.percentile(times, 99) * 1e3)


def served(policy: Policy, device, n: int, per_session: int, seconds: float, frames: str = "json") -> dict:
    """A real server (this process) under ``n`` agents of load clients (a process of their own)."""
    sessions = n // per_session
    limits = ServeLimits(max_agents=n, max_sessions=sessions + 2,
                         max_agents_per_session=per_session)
    ticker = Ticker(Backend(lambda: RolloutEngine(policy, device=device, seed=0), standing_start), on_step=None)
    metrics = ticker.metrics
    app = create_app(SessionManager(ticker, SceneCatalog(), limits))
    with serving_in_thread(app, limits, ws_ping_interval=None) as (address, _), \
            LoadClients(address, sessions, per_session, seconds, frames=frames) as load:
        load.expect("ready", 600)
        missed, first = metrics.missed_ticks, metrics.steps
        load.expect("end", seconds + 120)
        missed, steps = metrics.missed_ticks - missed, metrics.steps - first
        latencies = np.asarray(list(metrics.latencies)[-steps:] if steps else [np.nan]) * 1e3  # a bounded deque
        record = load.result(120)
    if record["errors"]:
        raise RuntimeError(f"{n} agents: {record['errors'][:3]}")
    counts = [len(ticks) for ticks in record["ticks"].values()]
    rate = min(counts) / seconds if counts else 0.0
    return {"p50": float(np.percentile(latencies, 50)), "p99": float(np.percentile(latencies, 99)), "missed": missed,
            "rate": rate, "realtime": missed == 0 and rate >= 0.95 * TICK_HZ}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="paper", choices=["paper", "tiny"])
    parser.add_argument("--agents", default="16,32,64,128", help="comma-separated agent counts")
    parser.add_argument("--agents-per-session", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--store", type=Path, help="a MOB store with statistics (default: a small demo store)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--frames", default="json", choices=["json", "binary"],
                        help="how the clients ask for their frames (hello frames)")
    parser.add_argument("--precision", default="float32", choices=["float32", "int8"],
                        help="int8: the controller's heavy linear layers in int8 (CPU; hoi-serve --precision int8)")
    args = parser.parse_args()
    counts = [int(v) for v in args.agents.split(",")]
    if any(n < 1 or n % args.agents_per_session for n in counts):
        parser.error(f"--agents: every count must be a positive multiple of --agents-per-session "
                     f"({args.agents_per_session})")
    cuda = torch.cuda.is_available() and args.precision == "float32"  # int8 runs on the CPU
    device = torch.device(("cuda" if cuda else "cpu") if args.device == "auto" else args.device)
    if args.precision == "int8" and device.type != "cpu":
        parser.error("--precision int8 runs on the CPU")
    if args.store is None:
        from train_step import demo_store  # bench/ is on sys.path when this file runs as a script

        args.store = demo_store(Path(tempfile.mkdtemp(prefix="mob-serve-bench-")))
    policy = fresh_policy(args.config, args.store, device, args.precision)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"hoi-serve at {TICK_HZ:.0f} Hz, config {args.config} ({args.precision}), {args.agents_per_session} agents "
          f"per session, {args.frames} frames, {args.seconds:.0f} s per row, {name}")
    print(f"| {'agents':>6} | {'engine p50 ms':>13} | {'engine p99 ms':>13} | {'served p50 ms':>13} | "
          f"{'served p99 ms':>13} | {'served/engine p50':>17} | {'missed ticks':>12} | {'client Hz':>9} | real time |")
    print("|" + "|".join("-" * (w + 2) for w in (6, 13, 13, 13, 13, 17, 12, 9, 9)) + "|")
    best = 0
    for n in counts:
        e50, e99 = engine_alone(policy, device, n, min(args.seconds, 3.0))
        s = served(policy, device, n, args.agents_per_session, args.seconds, args.frames)
        best = n if s["realtime"] else best
        print(f"| {n:>6} | {e50:>13.1f} | {e99:>13.1f} | {s['p50']:>13.1f} | {s['p99']:>13.1f} | "
              f"{s['p50'] / e50:>16.2f}x | {s['missed']:>12} | {s['rate']:>9.1f} | {'yes' if s['realtime'] else 'no':>9} |",
              flush=True)
    print(f"most agents served in real time: {best if best else 'none of those tried'}; goal: 64 (paper config, CPU), "
          "10,000 on a GPU")


if __name__ == "__main__":
    main()
