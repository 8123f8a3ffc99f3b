"""Helpers of the ``hoi-serve`` tests: a real uvicorn server on a loopback port in a thread, and
a small synchronous client (the ``websockets`` library's own)."""

from __future__ import annotations

import asyncio
import json
import time
from contextlib import contextmanager


@contextmanager
def running_server(app, ws_max_size: int = 16 << 20):
    """Serve ``app`` on 127.0.0.1 at a free port in a thread, as ``hoi-serve`` does (its listening
    socket, its send buffer size; :func:`hoi_controller.serve.app.serving_in_thread`); yields
    ``(host:port, server)``."""
    from hoi_controller.serve.app import serving_in_thread
    from hoi_controller.serve.sessions import ServeLimits

    manager = getattr(app.state, "manager", None)
    limits = manager.limits if manager is not None else ServeLimits()
    with serving_in_thread(app, limits, ws_max_size=ws_max_size, ws_ping_interval=None) as running:
        yield running


def recv_json(ws, timeout: float = 10.0, skip=("frame",)) -> dict:
    """The next message that is not of a type in ``skip``."""
    deadline = time.monotonic() + timeout
    while True:
        message = json.loads(ws.recv(timeout=max(0.01, deadline - time.monotonic())))
        if message.get("type") not in skip:
            return message


def dial(address: str, query: str = ""):
    """A sync WebSocket client connected to ``/ws`` (entered: the caller closes it, or uses ``with``)."""
    from websockets.sync.client import connect

    return connect(f"ws://{address}/ws{query}", max_size=None, open_timeout=20).__enter__()


def open_session(address: str, preset: str = "floor", agents: int = 1, mode: str = "realtime", spacing: float = 1.0):
    """A connected sync client that said hello, set ``preset`` and added ``agents`` agents in a row;
    returns ``(ws, agent ids)``."""
    ws = dial(address)
    ws.send(json.dumps({"type": "hello", "version": 1, "mode": mode}))
    assert recv_json(ws)["type"] == "welcome"
    ws.send(json.dumps({"type": "scene", "preset": preset}))
    assert recv_json(ws, timeout=30)["type"] == "scene_ready"
    ids = []
    if agents:
        ws.send(json.dumps({"type": "add_agents", "agents": [
            {"position": [spacing * (i - agents / 2), 0.0, 0.0], "heading": 0.0} for i in range(agents)]}))
        reply = recv_json(ws, timeout=30)
        assert reply["type"] == "agents_added", reply
        ids = reply["agents"]
    return ws, ids


def run_async(coro):
    return asyncio.new_event_loop().run_until_complete(coro)
