"""The server's clock: one batched rollout-engine step per 100 ms tick for every realtime session.

All engine work runs on ONE thread (``hoi-engine``), so the engines need no locks and the event
loop stays free to read and send frames while the network runs. That thread is also the clock:
it steps at each tick's due time whatever the event loop is doing, then hands the step of all
realtime agents to the event loop (:attr:`Ticker.on_step`), which fans it out to every
session's send queue (:meth:`Session.offer <hoi_controller.serve.sessions.Session.offer>`) and
never waits on a client; meanwhile the thread runs the jobs sessions asked for (adding agents,
goals, scene changes: :meth:`Ticker.call`) until the next tick is due.

Tick ``k`` is due at ``start + k * period``; it is *missed* when its step has not finished, or its
frames have not been handed to the sessions, by the next one's due time. After a late step the
clock skips to the next due time still ahead (the skipped ticks count as missed too), so a stall
is never made up by a burst of steps.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from hoi_controller.trajectory import StepResult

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
class Metrics:
    """Counters and the latest step latencies (s) that ``/metrics`` reports."""

    ticks: int = 0
    # ticks whose step finished after the next tick was due, skipped ticks included (engine thread)
    overrun_ticks: int = 0
    # of those, ticks missed while the engine's own step took longer than a tick (the controller
    # is too slow for this many agents on this device; the rest are the server's fault)
    missed_ticks_engine: int = 0
    # ticks whose frames reached the sessions' queues after the next tick was due (event loop)
    late_ticks: int = 0
    steps: int = 0
    dropped_clients: int = 0
    sessions_opened: int = 0
    errors_sent: int = 0
    tick_errors: int = 0  # ticks whose engine step or fan-out raised (the clock went on)
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2000))

    @property
    def missed_ticks(self) -> int:
        """Ticks missed: stepped late, or handed to the sessions late (counted once each)."""
        return self.overrun_ticks + self.late_ticks

    def latency_percentiles(self) -> dict[str, float | None]:
        """p50 / p99 / max of the recent engine step latencies, in milliseconds (None before any)."""
        if not self.latencies:
            return {"p50_ms": None, "p99_ms": None, "max_ms": None}
        values = np.asarray(self.latencies) * 1e3
        return {"p50_ms": float(np.percentile(values, 50)), "p99_ms": float(np.percentile(values, 99)),
                "max_ms": float(values.max())}


_STOP = object()  # ends the engine thread
_WAKE = object()  # makes it look at the clock again


class Ticker:
    """Owns the realtime engine and the engine thread, which is also the clock (module docstring).

    ``on_step(arrays, tick)`` is called on the event loop after every realtime step with the
    step of all realtime agents; the server fans it out to sessions. A tick whose step or
    ``on_step`` raises is logged and counted (:attr:`Metrics.tick_errors`) and the clock goes on;
    after :data:`TICK_ERRORS_TO_REPORT` such ticks in a row ``on_error(message)`` is called on the
    event loop (the server sends realtime sessions an ``error`` frame), again every as many failures.
    Ticks run while :meth:`run` runs; :meth:`call` works with or without them.
    """

    def __init__(self, backend: Backend, on_step: Callable[[StepResult, int], None], hz: float = TICK_HZ) -> None:
        self.backend, self.on_step, self.period = backend, on_step, 1.0 / hz
        self.hz = hz
        self.metrics = Metrics()
        self.realtime_agents = 0
        self.on_error: Callable[[str], None] = lambda message: None
        self.failing = 0  # ticks failed in a row
        self._engine = None
        self._stopped = asyncio.Event()
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._start = threading.Lock()
        self._closed = False
        self._ended = False  # the engine thread has ended (close(), or an error that escaped it)
        self._clock: asyncio.AbstractEventLoop | None = None  # the loop run() ticks for, while it runs
        self._delivered = threading.Event()  # the last step's hand-off has run on the loop
        self._delivered.set()

    @property
    def engine(self):
        """The realtime engine (made on first use, on the engine thread)."""
        if self._engine is None:
            self._engine = self.backend.make_engine()
        return self._engine

    def _thread_started(self) -> None:
        with self._start:
            self._thread_started_locked()

    def _thread_started_locked(self) -> None:
        if self._closed:
            raise RuntimeError("the server's engine thread has been closed")
        if self._ended:
            raise RuntimeError("the server's engine thread has ended")
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="hoi-engine", daemon=True)
            self._thread.start()

    async def call(self, fn: Callable, *args):
        """Run ``fn(*args)`` on the engine thread, between ticks; its result (or exception)."""
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        with self._start:  # not after close()'s stop: a job behind it would never be settled
            self._thread_started_locked()
            self._jobs.put((fn, args, loop, future))
        return await future

    async def run(self) -> None:
        """Tick until :meth:`stop`."""
        self._clock = asyncio.get_running_loop()
        self._thread_started()
        self._jobs.put(_WAKE)
        try:
            await self._stopped.wait()
        finally:
            self._clock = None
            self._jobs.put(_WAKE)

    # --- the engine thread --------------------------------------------------------------------

    def _work(self) -> None:
        try:
            self._clock_loop()
        finally:  # however it ends: no caller waits forever, and run() (so /healthz) ends too
            with self._start:  # call() puts no job after this
                self._ended = True
                self._cancel_pending()
            clock = self._clock
            if clock is not None and not self._closed:
                log.error("the engine thread ended")
                _post(clock, self.stop)

    def _clock_loop(self) -> None:
        due = None  # when the next tick is due (time.monotonic), while run() runs
        while True:
            loop = self._clock
            if loop is None:
                due = None
            elif due is None:
                due = time.monotonic()
            wait = None if due is None else due - time.monotonic()
            try:
                job = self._jobs.get(timeout=wait) if wait is None or wait > 0 else None
            except queue.Empty:
                job = None
            if job is _STOP:
                break
            if job is _WAKE:
                continue
            if job is not None:
                self._run_job(*job)
                continue
            if loop is not None and due is not None:
                due = self._tick(loop, due)

    def _run_job(self, fn, args, loop, future) -> None:
        try:
            result, error = fn(*args), None
        except BaseException as exc:  # handed to the caller, whatever it is
            result, error = None, exc
        _post(loop, _settle, future, result, error)

    def _tick(self, loop, due: float) -> float:
        """The tick due at ``due`` (now); returns when the next one is due."""
        deadline, arrays, latency = due + self.period, None, 0.0
        # at most one step waits for the event loop: a loop that falls behind delays the clock
        # (its ticks count as missed) instead of piling steps up in memory
        while not self._delivered.wait(self.period):
            if self._clock is None or self._closed:
                break
        if self.realtime_agents > 0:
            try:
                start = time.perf_counter()
                arrays = self.engine.step().numpy()
                latency = time.perf_counter() - start
                self.metrics.latencies.append(latency)
                self.metrics.steps += 1
            except Exception as exc:  # one bad step must not end the clock of every session
                _post(loop, self._failed, exc)
        tick = self.metrics.ticks
        self.metrics.ticks += 1
        now, following = time.monotonic(), deadline
        if now > deadline:  # this tick ran into the next one's slot: skip to the next due time ahead
            skipped = int((now - deadline) // self.period) + 1
            self.metrics.overrun_ticks += skipped
            if latency > self.period:
                self.metrics.missed_ticks_engine += skipped
            self.metrics.ticks += skipped - 1
            following += skipped * self.period
        if arrays is not None:
            self._delivered.clear()
            if not _post(loop, self._deliver, arrays, tick, deadline if now <= deadline else None):
                self._delivered.set()
        return following

    def _cancel_pending(self) -> None:
        while True:
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                return
            if isinstance(job, tuple):
                _post(job[2], job[3].cancel)

    # --- on the event loop ----------------------------------------------------------------------

    def _deliver(self, arrays: StepResult, tick: int, deadline: float | None) -> None:
        """Fan a step out; ``deadline``: when the next tick is due (None: the step itself was late)."""
        try:
            self.on_step(arrays, tick)
            self.failing = 0  # a tick that stepped and fanned out: the failures in a row end
        except Exception as exc:
            self._failed(exc)
        finally:
            self._delivered.set()
        if deadline is not None and time.monotonic() > deadline:  # handed out after the next tick was due
            self.metrics.late_ticks += 1

    def _failed(self, exc: Exception) -> None:
        self.metrics.tick_errors += 1
        self.failing += 1
        log.error("tick %d: the realtime step failed (%d in a row)", self.metrics.ticks, self.failing,
                  exc_info=(type(exc), exc, exc.__traceback__))
        if self.failing % TICK_ERRORS_TO_REPORT == 0:
            try:
                self.on_error(f"the server's engine step failed {self.failing} ticks in a row "
                              f"({type(exc).__name__}: {str(exc)[:200]})")
            except Exception:
                log.exception("reporting the failing step")

    def stop(self) -> None:
        self._stopped.set()

    def close(self) -> None:
        """End the engine thread: the job it runs finishes, queued ones are cancelled, later calls fail."""
        with self._start:
            self._closed = True
            thread = self._thread
            self._cancel_pending()
            self._jobs.put(_STOP)
        if thread is not None:
            thread.join()


def _settle(future: asyncio.Future, result, error) -> None:
    if future.cancelled():
        return
    if isinstance(error, StopIteration):  # a future refuses it (it would end a coroutine)
        error = RuntimeError(f"the job raised StopIteration: {error}")
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


def _post(loop: asyncio.AbstractEventLoop, fn: Callable, *args) -> bool:
    """``fn(*args)`` on ``loop`` from the engine thread; False once the loop is closed (dropped)."""
    try:
        loop.call_soon_threadsafe(fn, *args)
        return True
    except RuntimeError:
        return False
