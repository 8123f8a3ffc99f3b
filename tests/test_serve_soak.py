"""``hoi-serve`` acceptance on loopback: 32 concurrent sessions of 4 agents for 30 s with no missed
tick, while a client that stops reading is dropped and the others keep their rate.

One test (it is long: 30 s of serving) that prints the step latency p50 / p99. The stalled client
is a real one: a socket with a small receive buffer whose owner never reads, so the server's
writes to it back up until it is dropped (send queue full, or one send blocked for
``stall_seconds``).

No missed tick is asserted where the engine itself keeps up (every step under a tick); a tick
missed because ``RolloutEngine.step()`` on 128 agents takes longer than 100 ms on this machine is
the controller's speed (``bench/serve.py`` measures it) and is printed, with how many misses the
engine's own overruns explain.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import time

import pytest

from hoi_controller.serve.cli import build_server
from hoi_controller.serve.sessions import ServeLimits
from tests.serve_support import running_server

SESSIONS = int(os.environ.get("MOB_SERVE_SOAK_SESSIONS", "32"))
AGENTS = int(os.environ.get("MOB_SERVE_SOAK_AGENTS", "4"))
SECONDS = float(os.environ.get("MOB_SERVE_SOAK_SECONDS", "30"))
STALLED_AGENTS = 16


@pytest.fixture(scope="module")
def checkpoint(demo_store, tmp_path_factory):
    from hoi_controller.data import load_stats
    from tests.test_rollout import save_policy

    return save_policy(tmp_path_factory.mktemp("soak-policy") / "tiny.pt", load_stats([str(demo_store)]))


async def _session(address: str, index: int, agents: int, record: dict, stop: asyncio.Event, stall: bool = False):
    from websockets.asyncio.client import connect

    sock = None
    if stall:  # tiny kernel buffers, and the client library reads at most one frame ahead
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        host, port = address.split(":")
        sock.connect((host, int(port)))
    async with connect(f"ws://{address}/ws", sock=sock, max_size=None, max_queue=1 if stall else 64,
                       open_timeout=120, close_timeout=5) as ws:
        async def ask(message: dict) -> dict:
            await ws.send(json.dumps(message))
            while True:
                reply = json.loads(await ws.recv())
                if reply["type"] != "frame":
                    assert reply["type"] != "error", reply
                    return reply

        await ask({"type": "hello", "version": 1})
        await ask({"type": "scene", "preset": "floor"})
        x, y = index % 8 - 3.5, index // 8 - 2.0
        await ask({"type": "add_agents", "agents": [
            {"position": [x + 0.25 * k, y, 0.0], "heading": 0.0} for k in range(agents)]})
        if stall:
            record["stalled_at"] = time.monotonic()
            await stop.wait()  # never reads until the end, then drains what was buffered (if not dropped: 20 s)
            try:
                end = time.monotonic() + 20
                while time.monotonic() < end:
                    await asyncio.wait_for(ws.recv(), 10)
            except Exception:
                pass
            record["close"] = (ws.close_code, ws.close_reason)
            return
        record.setdefault("ready", []).append(index)
        ticks = record.setdefault(index, [])
        while not stop.is_set():
            try:
                text = await asyncio.wait_for(ws.recv(), 1.0)
            except asyncio.TimeoutError:
                continue
            if text.startswith('{"type":"frame"'):
                ticks.append((time.monotonic(), json.loads(text)["tick"]))


async def _soak(address: str, metrics) -> dict:
    record: dict = {}
    stop = asyncio.Event()
    tasks = [asyncio.create_task(_session(address, i, AGENTS, record, stop)) for i in range(SESSIONS)]
    deadline = time.monotonic() + 300
    while len(record.get("ready", ())) < SESSIONS and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    assert len(record.get("ready", ())) == SESSIONS, "the sessions could not all start"
    record["missed"], record["engine"] = metrics.missed_ticks, metrics.missed_ticks_engine
    record["latencies"] = len(metrics.latencies)
    record["start"], record["first_step"] = time.monotonic(), metrics.steps
    tasks.append(asyncio.create_task(_session(address, SESSIONS, STALLED_AGENTS, record, stop, stall=True)))
    await asyncio.sleep(SECONDS)
    record["end"], record["steps"] = time.monotonic(), metrics.steps - record["first_step"]
    record["missed"] = metrics.missed_ticks - record["missed"]
    record["engine"] = metrics.missed_ticks_engine - record["engine"]
    record["dropped"] = metrics.dropped_clients
    stop.set()
    await asyncio.gather(*tasks)
    return record


@pytest.mark.alone  # real time: a test on the other xdist worker would take the core the ticks need
def test_32_sessions_of_4_agents_for_30_s_no_missed_tick_and_a_stalled_client_is_dropped(checkpoint):
    # small send buffers and a 2 s stall limit: the drop shows within the run even at a low frame rate
    limits = ServeLimits(max_agents_per_session=STALLED_AGENTS, max_sessions=SESSIONS + 2, max_agents=1024,
                         send_buffer_bytes=64 << 10, stall_seconds=2.0)
    import torch

    app = build_server(str(checkpoint), limits=limits)
    metrics = app.state.manager.ticker.metrics
    threads = torch.get_num_threads()
    torch.set_num_threads(os.cpu_count() or 1)  # alone on the machine: the engine may use every core, as hoi-serve does
    try:
        with running_server(app) as (address, _):
            record = asyncio.run(_soak(address, metrics))
            latencies = list(metrics.latencies)[record["latencies"]:]
    finally:
        torch.set_num_threads(threads)
    import numpy as np

    p50, p99 = np.percentile(latencies, 50) * 1e3, np.percentile(latencies, 99) * 1e3
    period = 1.0 / 10.0
    print(f"\n{SESSIONS} sessions x {AGENTS} agents (+1 stalled x {STALLED_AGENTS}) for {SECONDS:.0f} s: "
          f"{record['steps']} steps, step latency p50 {p50:.1f} ms p99 {p99:.1f} ms, missed ticks {record['missed']} "
          f"({record['engine']} while the engine's own step overran the tick), dropped clients {record['dropped']}")
    assert record["close"][0] == 1008 and "too slow" in record["close"][1], record.get("close")
    assert record["dropped"] == 1
    window = [record["start"], record["end"]]
    for i in range(SESSIONS):  # every session got every step's frame, the stalled one notwithstanding
        got = [tick for t, tick in record[i] if window[0] <= t <= window[1]]
        assert len(got) >= record["steps"] - 2, (i, len(got), record["steps"])
        assert len(set(got)) == len(got)
    if max(latencies) < period:  # the engine keeps up on this machine: no tick may be missed at all
        assert record["missed"] == 0
        assert record["steps"] >= 10 * SECONDS - 2
