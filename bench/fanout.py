"""The server's per-tick fan-out: one step's frames for N agents, JSON against binary, same run.

Run: ``python bench/fanout.py [--agents 128,1024,10000] [--per-session 4,64] [--repeats 5]``.
What ``SessionManager.on_step`` does on the event loop each tick besides queueing: encode each
session's ``frame`` of its own agents. The baseline is the JSON frame (``encode_frame``: numbers
rounded to 5 decimals, written by orjson); against it the binary frame
(``hoi_controller.serve.binary``: the same arrays as float32 bytes). The step is a made-up one
(random poses): the cost depends on the counts, not the values. A tick is 100 ms, and this is
only part of what the event loop does in it; the WebSocket writes come on top.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hoi_controller.serve.binary import encode_binary_frame
from hoi_controller.serve.sessions import encode_frame
from hoi_controller.trajectory import StepResult


def made_up_step(n: int, seed: int = 0) -> StepResult:
    rng = np.random.default_rng(seed)
    return StepResult(ids=np.arange(n), t=np.full(n, 12.3), joints=rng.normal(size=(n, 22, 3)).astype(np.float32),
                      poses=rng.normal(size=(n, 22, 3)).astype(np.float32), trans=rng.normal(size=(n, 3)).astype(np.float32),
                      reached=rng.random(n) < 0.5, done=np.zeros(n, bool), goal_distance=rng.random(n).astype(np.float32),
                      penetration=rng.integers(0, 50, n), goal_world=np.zeros((n, 5, 3)), goal_mask=np.zeros((n, 5), bool))


def fan_out(encode, step: StepResult, groups: list[np.ndarray], repeats: int) -> tuple[float, int]:
    """Median seconds to encode every group's frame, and the bytes of one tick's frames."""
    times, size = [], 0
    for _ in range(repeats):
        start = time.perf_counter()
        frames = [encode(123, 12.3, step, rows) for rows in groups]
        times.append(time.perf_counter() - start)
        size = sum(len(f) for f in frames)
    return float(np.median(times)), size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="128,1024,10000", help="comma-separated agent counts")
    parser.add_argument("--per-session", default="4,64", help="comma-separated agents per session")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print("| agents | per session | JSON ms/tick | JSON MB | binary ms/tick | binary MB | JSON / binary | "
          "JSON µs/agent | binary µs/agent |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in [int(v) for v in args.agents.split(",")]:
        step = made_up_step(n)
        for per in [int(v) for v in args.per_session.split(",")]:
            groups = [np.arange(s, min(s + per, n)) for s in range(0, n, per)]
            text, text_bytes = fan_out(encode_frame, step, groups, args.repeats)
            binary, binary_bytes = fan_out(encode_binary_frame, step, groups, args.repeats)
            print(f"| {n:,} | {per} | {text * 1e3:.1f} | {text_bytes / 1e6:.2f} | {binary * 1e3:.2f} | "
                  f"{binary_bytes / 1e6:.2f} | {text / binary:.1f}x | {text / n * 1e6:.1f} | {binary / n * 1e6:.2f} |",
                  flush=True)
    print("a tick is 100 ms of the event loop's time for every session's frames, their writes and the requests")


if __name__ == "__main__":
    main()
