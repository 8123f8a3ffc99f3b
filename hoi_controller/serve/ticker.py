"""The server's clock: one batched rollout-engine step per 100 ms tick for every realtime session.

All engine work runs on ONE worker thread (:attr:`Ticker.executor`), so the engines need no
locks and the event loop stays free to read and send frames while the network runs. Adding
agents, goals and scene changes are jobs on that thread between ticks; a tick is one
``engine.step()`` over the agents of all realtime sessions at once, whose result is handed
to every session's send queue (:meth:`Session.offer
<hoi_controller.serve.sessions.Session.offer>`), which never waits on a client.

Tick ``k`` is due at ``start + k * period``; it is *missed* when its step has not finished by
the next one's due time. After a miss the clock skips to the next due time still ahead (the
skipped ticks count as missed too), so a stall is never made up by a burst of steps.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

#: The controller's step rate (Hz): one step is 1/10 s of motion.
TICK_HZ = 10.0
#: Failed ticks in a row after which realtime sessions are told (``on_error``) the engine is failing.
TICK_ERRORS_TO_REPORT = 3

log = logging.getLogger("hoi_controller.serve")


@dataclass
class Backend:
    """What the server runs agents with: ``make_engine()`` -> a new
    :class:`~hoi_controller.rollout.RolloutEngine` on the shared policy, and
    ``standing_start(position [n, 3], heading [n])`` -> its ``AgentStart``."""

    make_engine: Callable[[], Any]
    standing_start: Callable[[Any, Any], Any]
    description: str = ""

    @classmethod
    def from_policy(cls, policy, device=None, seed: int = 0) -> Backend:
        from hoi_controller.rollout import RolloutEngine, standing_start

        def make():
            return RolloutEngine(policy, device=device, seed=seed)

        return cls(make, standing_start, description=str(getattr(policy, "source", "")))


@dataclass
class StepArrays:
    """One engine step as numpy, one row per agent (shapes as ``StepResult``'s, float32)."""

    ids: np.ndarray
    t: np.ndarray
    joints: np.ndarray
    poses: np.ndarray
    trans: np.ndarray
    reached: np.ndarray
    done: np.ndarray
    goal_distance: np.ndarray
    penetration: np.ndarray

    @classmethod
    def from_result(cls, result) -> StepArrays:
        def arr(x, dtype):
            if hasattr(x, "detach"):
                x = x.detach().cpu().numpy()
            return np.asarray(x, dtype=dtype)

        return cls(arr(result.ids, np.int64), arr(result.t, np.float32), arr(result.joints, np.float32),
                   arr(result.poses, np.float32), arr(result.trans, np.float32), arr(result.reached, bool),
                   arr(result.done, bool), arr(result.goal_distance, np.float32), arr(result.penetration, np.int64))


@dataclass
class Metrics:
    """Counters and the latest step latencies (s) that ``/metrics`` reports."""

    ticks: int = 0
    missed_ticks: int = 0
    # of those, ticks missed while the engine's own step took longer than a tick (the controller
    # is too slow for this many agents on this device; the rest are the server's fault)
    missed_ticks_engine: int = 0
    steps: int = 0
    dropped_clients: int = 0
    sessions_opened: int = 0
    errors_sent: int = 0
    tick_errors: int = 0  # ticks whose engine step or fan-out raised (the clock went on)
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2000))

    def latency_percentiles(self) -> dict[str, float | None]:
        """p50 / p99 / max of the recent engine step latencies, in milliseconds (None before any)."""
        if not self.latencies:
            return {"p50_ms": None, "p99_ms": None, "max_ms": None}
        values = np.asarray(self.latencies) * 1e3
        return {"p50_ms": float(np.percentile(values, 50)), "p99_ms": float(np.percentile(values, 99)),
                "max_ms": float(values.max())}


class Ticker:
    """Owns the realtime engine and the engine thread; :meth:`run` is the tick loop.

    ``on_step(arrays, tick)`` is called on the event loop after every realtime step with the
    step of all realtime agents; the server fans it out to sessions. A tick whose step or
    ``on_step`` raises is logged and counted (:attr:`Metrics.tick_errors`) and the clock goes on;
    after :data:`TICK_ERRORS_TO_REPORT` such ticks in a row ``on_error(message)`` is called (the
    server sends realtime sessions an ``error`` frame), again every as many failures.
    """

    def __init__(self, backend: Backend, on_step: Callable[[StepArrays, int], None], hz: float = TICK_HZ) -> None:
        self.backend, self.on_step, self.period = backend, on_step, 1.0 / hz
        self.hz = hz
        self.executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="hoi-engine")
        self.metrics = Metrics()
        self.realtime_agents = 0
        self.on_error: Callable[[str], None] = lambda message: None
        self.failing = 0  # ticks failed in a row
        self._engine = None
        self._stopped = asyncio.Event()

    @property
    def engine(self):
        """The realtime engine (made on first use, on the engine thread)."""
        if self._engine is None:
            self._engine = self.backend.make_engine()
        return self._engine

    async def call(self, fn: Callable, *args):
        """Run ``fn(*args)`` on the engine thread, between ticks; its result (or exception)."""
        return await asyncio.get_running_loop().run_in_executor(self.executor, fn, *args)

    def _step(self) -> tuple[StepArrays, float]:
        start = time.perf_counter()
        arrays = StepArrays.from_result(self.engine.step())
        return arrays, time.perf_counter() - start

    async def run(self) -> None:
        """Tick until :meth:`stop`."""
        loop = asyncio.get_running_loop()
        due = loop.time()
        while not self._stopped.is_set():
            due += self.period
            latency = 0.0
            if self.realtime_agents > 0:
                try:
                    arrays, latency = await self.call(self._step)
                    self.metrics.latencies.append(latency)
                    self.metrics.steps += 1
                    self.on_step(arrays, self.metrics.ticks)
                    self.failing = 0
                except Exception as exc:  # one bad step must not end the clock of every session
                    self._failed(exc)
            self.metrics.ticks += 1
            now = loop.time()
            if now > due:  # this tick ran into the next one's slot: skip to the next due time ahead
                skipped = int((now - due) // self.period) + 1
                self.metrics.missed_ticks += skipped
                if latency > self.period:
                    self.metrics.missed_ticks_engine += skipped
                self.metrics.ticks += skipped - 1
                due += skipped * self.period
            try:
                await asyncio.wait_for(self._stopped.wait(), timeout=max(0.0, due - loop.time()))
            except asyncio.TimeoutError:
                pass

    def _failed(self, exc: Exception) -> None:
        self.metrics.tick_errors += 1
        self.failing += 1
        log.exception("tick %d: the realtime step failed (%d in a row)", self.metrics.ticks, self.failing)
        if self.failing % TICK_ERRORS_TO_REPORT == 0:
            try:
                self.on_error(f"the server's engine step failed {self.failing} ticks in a row "
                              f"({type(exc).__name__}: {str(exc)[:200]})")
            except Exception:
                log.exception("reporting the failing step")

    def stop(self) -> None:
        self._stopped.set()

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
