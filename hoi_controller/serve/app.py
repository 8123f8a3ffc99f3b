"""The ASGI app of ``hoi-serve`` (FastAPI): the WebSocket, the viewer page, health and metrics.

Routes:

* ``/ws``: the protocol (:mod:`hoi_controller.serve.protocol`), one session per connection;
* ``/``: the three.js viewer (``static/``, no network needed: three.js is vendored);
* ``/healthz``: ``{"ok": true, ...}`` while the tick loop runs (503 and ``"ok": false`` once it ended);
* ``/metrics``: sessions, agents, ticks, missed ticks, step latency p50/p99 (ms) and dropped
  clients, as Prometheus text, or JSON with ``?format=json``;
* ``/playback.json`` (``hoi-view`` only): the motion file and scene the viewer plays back.

With a ``token`` the WebSocket and ``/metrics`` need it (``?token=`` or ``Authorization:
Bearer``); the server refuses to bind beyond loopback without one (:func:`check_bind`).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import hmac
import ipaddress
import socket
from pathlib import Path

from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse
from fastapi.staticfiles import StaticFiles

from hoi_controller.serve.sessions import CLOSE_POLICY, CLOSE_TRY_LATER, SessionManager
from mob_builder.errors import MobError

STATIC = Path(__file__).resolve().parent / "static"


class ServeError(MobError):
    """A server that cannot start as asked (a non-loopback bind without a token...)."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, token: str | None) -> None:
    """Refuse a bind beyond loopback without a token: anyone on the network could drive the GPU."""
    if not is_loopback(host) and not token:
        raise ServeError(f"--host {host} is not a loopback address: give --token (or MOB_SERVE_TOKEN) so that "
                         "only clients that know it can connect")


def listening_socket(host: str, port: int, send_buffer_bytes: int) -> socket.socket:
    """A bound, listening TCP socket whose accepted connections get ``send_buffer_bytes`` of kernel
    send buffer (Linux copies SO_SNDBUF to them): loopback's autotuned buffers hold megabytes, which
    would hide a stalled client from its send queue for minutes."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, send_buffer_bytes)
    sock.bind((host, port))
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def uvicorn_config(app, limits, **overrides):
    """hoi-serve's uvicorn settings for ``app`` under ``limits`` (``overrides``: any other
    ``uvicorn.Config`` keyword). WebSocket permessage-deflate is off: compressing every client's
    frame of every tick took over half of the event loop's time (py-spy, 32 sessions of 4
    agents), time the tick cannot spare, to save bandwidth that 10 Hz pose frames (about 1.2 kB an
    agent) do not need."""
    import uvicorn

    options = dict(log_level="warning", ws_max_size=limits.max_message_bytes + 1024, ws_ping_interval=20.0,
                   ws_ping_timeout=20.0, ws_per_message_deflate=False)
    return uvicorn.Config(app, **dict(options, **overrides))


@contextlib.contextmanager
def serving_in_thread(app, limits, host: str = "127.0.0.1", port: int = 0, **overrides):
    """Serve ``app`` as ``hoi-serve`` does (its listening socket and uvicorn settings, lifespan
    on) from a daemon thread of this process; yields ``("host:port", uvicorn.Server)`` once it
    accepts connections and stops it on exit. For tests and benchmarks that read the server's
    own state (``app.state.manager``) while clients load it; ``port`` 0 picks a free one."""
    import threading
    import time

    import uvicorn

    sock = listening_socket(host, port, limits.send_buffer_bytes)
    server = thread = None
    try:
        server = uvicorn.Server(uvicorn_config(app, limits, **dict({"lifespan": "on"}, **overrides)))
        thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="hoi-serve", daemon=True)
        thread.start()
        deadline = time.monotonic() + 60
        while not server.started:
            if time.monotonic() > deadline or not thread.is_alive():
                raise ServeError(f"the server on {host}:{sock.getsockname()[1]} did not start")
            time.sleep(0.02)
        yield f"{host}:{sock.getsockname()[1]}", server
    finally:
        if thread is not None:
            server.should_exit = True
            thread.join(timeout=30)
        sock.close()


def _token_ok(expected: str | None, query: dict, headers) -> bool:
    if not expected:
        return True
    given = query.get("token") or ""
    auth = headers.get("authorization") or ""
    if auth.lower().startswith("bearer "):
        given = auth[7:]
    return hmac.compare_digest(given.encode(), expected.encode())


def metrics_snapshot(manager: SessionManager | None) -> dict:
    """The numbers ``/metrics`` reports."""
    if manager is None:
        return {}
    m = manager.ticker.metrics
    return {"sessions": len(manager.sessions), "agents": manager.agent_count,
            "realtime_agents": manager.ticker.realtime_agents, "ticks": m.ticks, "missed_ticks": m.missed_ticks,
            "missed_ticks_engine": m.missed_ticks_engine, "late_ticks": m.late_ticks,
            "steps": m.steps, "dropped_clients": m.dropped_clients, "sessions_opened": m.sessions_opened,
            "errors_sent": m.errors_sent, "tick_errors": m.tick_errors, "step_latency": m.latency_percentiles()}


def _prometheus(snapshot: dict) -> str:
    lines = []
    for key, value in snapshot.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                lines.append(f"hoi_serve_step_latency_{sub} {'NaN' if v is None else v}")
        else:
            lines.append(f"hoi_serve_{key} {value}")
    return "\n".join(lines) + "\n"


def create_app(manager: SessionManager | None, token: str | None = None, playback: dict | None = None) -> FastAPI:
    """The app around ``manager`` (None: a viewer without a controller, for ``hoi-view``)."""

    @contextlib.asynccontextmanager
    async def lifespan(app):
        # the objects made so far (torch, FastAPI, pydantic, the model: about 330k) live as long as
        # the server; frozen, the collector's full passes skip them (one took 223 ms, two ticks)
        gc.collect()
        gc.freeze()
        task = asyncio.create_task(manager.ticker.run()) if manager is not None else None
        app.state.tick_task = task
        try:
            yield
        finally:
            if task is not None:
                manager.ticker.stop()
                await task
                manager.ticker.close()

    app = FastAPI(title="hoi-serve", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)
    app.state.manager = manager
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/")
    async def page():
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    @app.get("/healthz")
    async def healthz():
        if manager is None:
            return {"ok": True, "mode": "view"}
        task = getattr(app.state, "tick_task", None)
        ticking = task is not None and not task.done()  # a dead tick loop serves no one
        body = {"ok": ticking, "mode": "serve", "sessions": len(manager.sessions),
                "ticks": manager.ticker.metrics.ticks, "tick_errors": manager.ticker.metrics.tick_errors}
        return body if ticking else JSONResponse(dict(body, error="the tick loop has ended"), status_code=503)

    @app.get("/metrics")
    async def metrics(request: Request, format: str = "prometheus"):
        if not _token_ok(token, dict(request.query_params), request.headers):
            return PlainTextResponse("token required\n", status_code=401)
        snapshot = metrics_snapshot(manager)
        if format == "json":
            return JSONResponse(snapshot)
        return PlainTextResponse(_prometheus(snapshot))

    @app.get("/playback.json")
    async def playback_json():
        if playback is None:
            return JSONResponse({"error": "this server is not playing a file back"}, status_code=404)
        return JSONResponse(playback)

    @app.websocket("/ws")
    async def ws(websocket: WebSocket):
        if manager is None:
            await websocket.close(code=CLOSE_POLICY, reason="this server only plays a file back")
            return
        if not _token_ok(token, dict(websocket.query_params), websocket.headers):
            await websocket.close(code=CLOSE_POLICY, reason="token required")  # refused handshake: HTTP 403
            return
        await websocket.accept()

        async def send(message: str | bytes):
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)

        async def close(code: int, reason: str):
            await websocket.close(code=code, reason=reason)

        peer = f"{websocket.client.host}:{websocket.client.port}" if websocket.client else ""
        session = manager.open(send, close, peer)
        if session is None:
            await websocket.close(code=CLOSE_TRY_LATER, reason=f"server full ({manager.limits.max_sessions} sessions)")
            return
        try:
            while not session.closing:
                event = await websocket.receive()
                if event["type"] == "websocket.disconnect":
                    break
                data = event.get("text")
                if data is None:
                    data = event.get("bytes") or b""
                await manager.handle(session, data)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            await manager.close(session)

    return app
