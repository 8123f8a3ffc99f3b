"""``hoi-serve`` under failure, with a stand-in engine (no controller): a tick whose step raises,
a dead tick loop in ``/healthz``, a huge mesh refused before voxelizing, uploaded scenes released
when their session ends, and concurrent adds held to the server's agent limit."""

from __future__ import annotations

import asyncio
import base64
import gc
import json
import time
import urllib.error
import urllib.request
import weakref

import numpy as np
import pytest

from hoi_controller.serve.protocol import ProtocolError, parse_client
from hoi_controller.serve.scenes import SceneCatalog
from hoi_controller.serve.sessions import ServeLimits, SessionManager
from hoi_controller.serve.ticker import Backend, Ticker
from hoi_controller.trajectory import StepResult


class FakeEngine:
    """Agents that stand still; ``fail_steps`` steps raise; ``add_delay`` s per add (engine thread)."""

    def __init__(self, fail_steps: int = 0, add_delay: float = 0.0) -> None:
        self.ids: list[int] = []
        self.next_id, self.fail_steps, self.add_delay = 0, fail_steps, add_delay

    def add_agents(self, start, scene, start_time=0.0):
        time.sleep(self.add_delay)
        new = list(range(self.next_id, self.next_id + len(start)))
        self.next_id += len(start)
        self.ids += new
        return np.asarray(new)

    def remove_agents(self, ids):
        gone = set(np.asarray(ids).tolist())
        self.ids = [i for i in self.ids if i not in gone]

    def set_scene(self, ids, scene):
        pass

    def step(self):
        if self.fail_steps > 0:
            self.fail_steps -= 1
            raise RuntimeError("engine broke")
        n = len(self.ids)
        return StepResult(ids=np.asarray(self.ids), t=np.zeros(n), joints=np.zeros((n, 22, 3)),
                          poses=np.zeros((n, 22, 3)), trans=np.zeros((n, 3)), reached=np.zeros(n, bool),
                          done=np.zeros(n, bool), goal_distance=np.zeros(n), penetration=np.zeros(n),
                          goal_world=np.zeros((n, 5, 3)), goal_mask=np.zeros((n, 5), bool))


def make_manager(engine: FakeEngine, hz: float = 50.0, **limits) -> SessionManager:
    backend = Backend(lambda: engine, lambda positions, headings: list(zip(positions, headings)))
    catalog = SceneCatalog(max_scene_voxels=limits.get("max_scene_voxels", 8 << 20))
    return SessionManager(Ticker(backend, None, hz=hz), catalog, ServeLimits(**limits))


def open_fake(manager: SessionManager):
    """A session whose transport collects the frames sent to it (parsed) in a list."""
    sent: list[dict] = []

    async def send(text):
        sent.append(json.loads(text))

    async def close(code, reason):
        pass

    return manager.open(send, close), sent


async def say(manager, session, **message):
    await manager.handle(session, json.dumps(message))
    await asyncio.sleep(0)  # let the sender task deliver


def obj_triangle(size: float) -> dict:
    text = f"v 0 0 0\nv {size} 0 0\nv 0 {size} 0\nf 1 2 3\n"
    return {"format": "obj", "data": base64.b64encode(text.encode()).decode(), "unit": 0.04}


def obj_box(size: float = 0.5) -> dict:
    v = [(x, y, z) for x in (0, size) for y in (0, size) for z in (0, size)]
    faces = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (3, 7, 8, 4), (1, 5, 7, 3), (2, 4, 8, 6)]
    text = "".join(f"v {x} {y} {z}\n" for x, y, z in v) + "".join("f " + " ".join(map(str, f)) + "\n" for f in faces)
    return {"format": "obj", "data": base64.b64encode(text.encode()).decode(), "unit": 0.1}


def test_a_mesh_unit_under_the_minimum_is_refused_by_field():
    scene = {"type": "scene", "mesh": dict(obj_box(), unit=0.01)}
    with pytest.raises(ProtocolError) as caught:
        parse_client(json.dumps(scene))
    assert caught.value.field == "mesh.unit"
    assert parse_client(json.dumps(dict(scene, mesh=dict(obj_box(), unit=0.02)))).mesh.unit == 0.02


def test_a_step_that_raises_once_is_counted_and_the_clock_goes_on():
    async def main():
        engine = FakeEngine(fail_steps=1)
        manager = make_manager(engine)
        manager.ticker.engine.ids = [0]
        manager.ticker.realtime_agents = 1
        task = asyncio.create_task(manager.ticker.run())
        await asyncio.sleep(0.3)
        alive = not task.done()
        manager.ticker.stop()
        await task
        manager.ticker.close()
        return manager.ticker.metrics, alive

    metrics, alive = asyncio.run(main())
    assert alive and metrics.tick_errors == 1
    assert metrics.steps >= 3  # the steps after the failure ran


def test_a_step_that_keeps_failing_sends_realtime_sessions_an_error():
    async def main():
        manager = make_manager(FakeEngine(fail_steps=10**6))
        session, sent = open_fake(manager)
        task = asyncio.create_task(manager.ticker.run())
        await say(manager, session, type="hello", version=1)
        await say(manager, session, type="scene", preset="floor")
        await say(manager, session, type="add_agents", agents=[{"position": [0.0, 0.0, 0.0]}])
        await asyncio.sleep(0.3)
        manager.ticker.stop()
        await task
        manager.ticker.close()
        return manager.ticker.metrics, sent

    metrics, sent = asyncio.run(main())
    errors = [m for m in sent if m["type"] == "error"]
    assert metrics.tick_errors >= 3 and errors, sent
    assert "engine step failed" in errors[0]["message"] and "engine broke" in errors[0]["message"]


def _ticking(ticker: Ticker, seconds: float, on_step=None):
    """Run ``ticker`` for ``seconds`` on a fresh loop with one realtime agent."""
    async def main():
        ticker.engine.ids = [0]
        ticker.realtime_agents = 1
        if on_step is not None:
            ticker.on_step = on_step
        task = asyncio.create_task(ticker.run())
        await asyncio.sleep(seconds)
        ticker.stop()
        await task
        ticker.close()

    asyncio.run(main())


def test_a_fan_out_that_keeps_failing_is_reported_as_failures_in_a_row():
    ticker = make_manager(FakeEngine()).ticker
    reports = []
    ticker.on_error = reports.append

    def broken(arrays, tick):
        raise ValueError("fan-out broke")

    _ticking(ticker, 0.3, broken)
    assert ticker.metrics.tick_errors >= 3 and reports and "fan-out broke" in reports[0]


def test_an_event_loop_that_falls_behind_holds_the_clock_back_instead_of_piling_steps_up():
    ticker = make_manager(FakeEngine(), hz=50.0).ticker
    backlog = []

    def slow(arrays, tick):  # the loop is blocked for 3 ticks at every hand-off
        backlog.append(ticker.metrics.steps - len(backlog))
        time.sleep(0.06)

    _ticking(ticker, 0.5, slow)
    assert len(backlog) >= 3 and max(backlog) <= 1  # never more than the step in hand waited
    assert ticker.metrics.missed_ticks > 0


def test_an_engine_thread_that_dies_ends_the_clock_and_fails_later_calls(monkeypatch):
    import threading

    ended = []  # the thread's SystemExit, which is what the test is about (not an unexpected error)
    monkeypatch.setattr(threading, "excepthook", lambda args: ended.append(args.exc_type))
    engine = FakeEngine()

    def fatal():
        raise SystemExit("engine gone")

    engine.step = fatal
    ticker = make_manager(engine).ticker

    async def main():
        ticker.engine.ids = [0]
        ticker.realtime_agents = 1
        await asyncio.wait_for(ticker.run(), 5)  # ends by itself
        with pytest.raises(RuntimeError, match="ended"):
            await ticker.call(lambda: None)
        other = Ticker(ticker.backend, None)
        try:
            with pytest.raises(RuntimeError, match="StopIteration"):  # a future refuses StopIteration itself
                await asyncio.wait_for(other.call(next, iter(())), 5)
        finally:
            other.close()

    asyncio.run(main())
    ticker._thread.join(5)
    assert ended == [SystemExit]


def test_the_server_freezes_what_it_made_before_serving_out_of_the_collector():
    """The startup's objects (torch, FastAPI, the model) are frozen when the server starts: a full
    collection over them took 223 ms, two ticks, whenever it fell due while serving."""
    from hoi_controller.serve.app import create_app
    from tests.serve_support import running_server

    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    try:
        with running_server(create_app(make_manager(FakeEngine()))):
            assert gc.get_freeze_count() > 10_000
    finally:
        gc.unfreeze()


def test_healthz_is_not_ok_once_the_tick_loop_has_ended():
    from hoi_controller.serve.app import create_app
    from tests.serve_support import running_server

    def get(url):
        try:
            with urllib.request.urlopen(url, timeout=5) as reply:
                return reply.status, json.loads(reply.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read())

    manager = make_manager(FakeEngine())
    app = create_app(manager)
    with running_server(app) as (address, _):
        status, body = get(f"http://{address}/healthz")
        assert status == 200 and body["ok"] is True
        assert "tick_errors" in get(f"http://{address}/metrics?format=json")[1]
        task = app.state.tick_task
        task.get_loop().call_soon_threadsafe(manager.ticker.stop)  # the loop ends: nothing ticks any more
        deadline = time.monotonic() + 2.0
        while (reply := get(f"http://{address}/healthz"))[0] == 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert reply[0] == 503 and reply[1]["ok"] is False


def test_load_clients_in_their_own_process_place_their_agents_and_count_every_frame():
    from hoi_controller.serve.app import create_app
    from hoi_controller.serve.loadgen import LoadClients
    from tests.serve_support import running_server

    engine = FakeEngine()
    manager = make_manager(engine, hz=20.0)
    with running_server(create_app(manager, token="s3cret")) as (address, _):
        with LoadClients(address, 3, 2, 1.5) as refused:  # no token: the sessions fail, and say so
            denied = refused.result(60)  # no "ready" line: the record comes first
        assert denied["ready"] == 0 and denied["ticks"] == {} and len(denied["errors"]) == 3
        assert all("HTTP 403" in e for e in denied["errors"]), denied["errors"]
        assert engine.ids == []
        with LoadClients(address, 3, 2, 1.5, token="s3cret") as load:
            load.expect("ready", 60)
            assert len(engine.ids) == 6  # 3 sessions x 2 agents, all placed before "ready"
            first = manager.ticker.metrics.steps
            load.expect("end", 30)
            steps = manager.ticker.metrics.steps - first
            record = load.result(60)
        with LoadClients(address, 2, 2, 1.0, token="s3cret", frames="binary") as binary:
            binary.expect("ready", 60)
            first = manager.ticker.metrics.steps
            binary.expect("end", 30)
            binary_steps = manager.ticker.metrics.steps - first
            binary_record = binary.result(60)
    assert record["errors"] == [] and record["ready"] == 3 and record["close"] is None
    for ticks in record["ticks"].values():  # every step's frame, each once
        assert len(ticks) >= steps - 2 and len(set(ticks)) == len(ticks)
    assert steps >= 15  # 1.5 s at 20 Hz, some slack for a loaded machine
    assert binary_record["errors"] == [] and len(binary_record["ticks"]) == 2  # the ticks read from binary frames
    for ticks in binary_record["ticks"].values():
        assert len(ticks) >= binary_steps - 2 and ticks == sorted(set(ticks))


def test_a_60_m_triangle_is_refused_before_voxelizing():
    async def main():
        manager = make_manager(FakeEngine(), max_scene_voxels=8 << 20)
        session, sent = open_fake(manager)
        await say(manager, session, type="hello", version=1)
        await say(manager, session, type="scene", mesh=obj_box())  # the mesh loader's imports, untimed
        start = time.perf_counter()
        await say(manager, session, type="scene", mesh=obj_triangle(60.0))
        return sent[-1], time.perf_counter() - start

    reply, seconds = asyncio.run(main())
    assert reply["type"] == "error" and reply["field"] == "mesh", reply
    assert "8,388,608" in reply["message"] and "voxels" in reply["message"]
    assert seconds < 0.5  # unbounded, the loader voxelized 154 M voxels first (seconds, 0.5 GB)


def test_an_uploaded_scene_is_released_when_its_session_closes():
    async def main():
        manager = make_manager(FakeEngine())
        session, sent = open_fake(manager)
        await say(manager, session, type="hello", version=1)
        await say(manager, session, type="scene", mesh=obj_box())
        assert sent[-1]["type"] == "scene_ready", sent[-1]
        scene = weakref.ref(session.scene)
        await manager.close(session)
        return manager, scene

    manager, scene = asyncio.run(main())
    gc.collect()
    assert scene() is None
    assert not manager._views


def test_concurrent_adds_stay_within_the_servers_agent_limit():
    async def main():
        manager = make_manager(FakeEngine(add_delay=0.1), max_agents=4, max_agents_per_session=4)
        opened = [open_fake(manager) for _ in range(2)]
        for session, _ in opened:
            await say(manager, session, type="hello", version=1)
            await say(manager, session, type="scene", preset="floor")
        add = {"type": "add_agents", "agents": [{"position": [0.0, 0.0, 0.0]}] * 3}
        await asyncio.gather(*(manager.handle(session, json.dumps(add)) for session, _ in opened))
        await asyncio.sleep(0)
        manager.ticker.close()
        return manager, [sent[-1] for _, sent in opened]

    manager, replies = asyncio.run(main())
    assert manager.agent_count <= 4 and manager._reserved == 0
    assert sorted(r["type"] for r in replies) == ["agents_added", "error"], replies
