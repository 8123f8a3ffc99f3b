"""Load clients for ``hoi-serve``, in a process of their own, as a game engine or a web page would
be: their frame parsing must not take the server's GIL (the soak test, ``bench/serve.py``, or a
check of a server you run yourself).

``python -m hoi_controller.serve.loadgen HOST:PORT --sessions 32 --agents 4 --seconds 30
[--stalled-agents 4] [--preset floor] [--token T] [--frames json|binary]`` opens SESSIONS realtime sessions of AGENTS
agents each (standing on a grid about the origin, heading +x) and prints ``ready`` once all of
them have their agents. With ``--stalled-agents`` it then opens one more session of that many
agents whose socket is never read (a tiny receive buffer: the server's writes back up until it
drops the client). It waits SECONDS, prints ``end``, and last one JSON line: ``ticks`` (per
session, the ticks of the frames it received between ``ready`` and ``end``), ``close`` (the
stalled session's close code and reason), ``errors`` and ``ready`` (sessions that got their
agents). Every wait is bounded; a session that fails puts its error in the JSON instead of hanging.

:class:`LoadClients` runs that process and reads its lines for a caller in Python.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import queue
import socket
import subprocess
import sys
import threading
import time
from urllib.parse import quote

from hoi_controller.serve.binary import HEADER

OPEN_SECONDS = 120  # the handshake of one session, on a machine busy serving the others
DRAIN_SECONDS = 20  # the stalled client reads what reached it after the run, at most this long
#: Agents stand on a square grid this far apart (m), closer when that would leave the 12 m floor.
SPACING = 0.6
FLOOR_HALF = 5.5


def positions(count: int) -> list[list[float]]:
    """``count`` standing positions ``[x, y, 0]`` (m) on a square grid centred on the origin."""
    side = max(1, math.ceil(math.sqrt(count)))
    spacing = min(SPACING, 2 * FLOOR_HALF / side)
    return [[(k % side - (side - 1) / 2) * spacing, (k // side - (side - 1) / 2) * spacing, 0.0] for k in range(count)]


async def _session(address: str, token: str | None, index: int, places: list, preset: str, record: dict,
                   stop: asyncio.Event, stall: bool = False, frames: str = "json") -> None:
    from websockets.asyncio.client import connect

    url = f"ws://{address}/ws" + (f"?token={quote(token)}" if token else "")
    sock = None
    if stall:  # tiny kernel buffers (set before connecting: the window is agreed then), and the
        # client library reads at most one frame ahead
        host, port = address.rsplit(":", 1)
        host = host.strip("[]")
        sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.settimeout(OPEN_SECONDS)
            sock.connect((host, int(port)))
            sock.settimeout(None)
        except OSError:
            sock.close()
            raise
    async with connect(url, sock=sock, max_size=None, max_queue=1 if stall else 64, open_timeout=OPEN_SECONDS,
                       close_timeout=5) as ws:
        async def ask(message: dict) -> dict:
            await ws.send(json.dumps(message))
            while True:
                text = await asyncio.wait_for(ws.recv(), OPEN_SECONDS)
                if isinstance(text, bytes):  # a binary frame
                    continue
                reply = json.loads(text)
                if reply["type"] != "frame":
                    if reply["type"] == "error":
                        raise RuntimeError(f"session {index}: {reply}")
                    return reply

        await ask({"type": "hello", "version": 1, "frames": frames})
        await ask({"type": "scene", "preset": preset})
        await ask({"type": "add_agents", "agents": [{"position": p, "heading": 0.0} for p in places]})
        if stall:
            await stop.wait()  # never reads until the end, then drains what was buffered (if not dropped)
            try:
                end = time.monotonic() + DRAIN_SECONDS
                while time.monotonic() < end:
                    await asyncio.wait_for(ws.recv(), 10)
            except Exception:
                pass
            record["close"] = [ws.close_code, ws.close_reason]
            return
        record["ready"].add(index)
        ticks = record["ticks"].setdefault(str(index), [])
        while not stop.is_set():
            try:
                text = await asyncio.wait_for(ws.recv(), 1.0)
            except asyncio.TimeoutError:
                continue
            if not record["window"]:
                continue
            if isinstance(text, bytes):
                ticks.append(HEADER.unpack_from(text)[1])
            elif text.startswith('{"type":"frame"'):
                ticks.append(json.loads(text)["tick"])


async def run(address: str, sessions: int, agents: int, seconds: float, stalled_agents: int = 0,
              preset: str = "floor", token: str | None = None, frames: str = "json", out=sys.stdout) -> dict:
    """The load of the module docstring against ``address`` (``host:port``); prints ``ready`` and
    ``end`` to ``out`` and returns the record the JSON line holds."""
    record: dict = {"ready": set(), "ticks": {}, "window": False, "errors": []}
    stop = asyncio.Event()
    places = positions(sessions * agents + stalled_agents)  # the stalled session's agents stand apart

    async def guarded(*args, **kwargs):
        try:
            await _session(*args, **kwargs)
        except Exception as exc:  # reported, never hung on
            record["errors"].append(f"{type(exc).__name__}: {exc}")

    tasks = [asyncio.create_task(guarded(address, token, i, places[i * agents:(i + 1) * agents], preset, record, stop,
                                         frames=frames)) for i in range(sessions)]
    deadline = time.monotonic() + OPEN_SECONDS * 2
    while len(record["ready"]) < sessions and time.monotonic() < deadline and not record["errors"]:
        await asyncio.sleep(0.05)
    if len(record["ready"]) == sessions:
        record["window"] = True
        print("ready", file=out, flush=True)
        if stalled_agents > 0:
            tasks.append(asyncio.create_task(guarded(address, token, sessions, places[sessions * agents:], preset, record, stop,
                                                     stall=True)))
        await asyncio.sleep(seconds)
        record["window"] = False
        print("end", file=out, flush=True)
    stop.set()
    # a session still in its handshake may wait OPEN_SECONDS; the record is printed all the same
    _, pending = await asyncio.wait(tasks, timeout=DRAIN_SECONDS + 30)
    for task in pending:
        task.cancel()
    if pending:
        record["errors"].append(f"{len(pending)} session(s) had not ended {DRAIN_SECONDS + 30} s after the run")
        await asyncio.wait(pending, timeout=5)
    return {"ticks": record["ticks"], "close": record.get("close"), "errors": record["errors"],
            "ready": len(record["ready"])}


class LoadClients:
    """``python -m hoi_controller.serve.loadgen`` in a child process, its output read on a thread
    (every wait for a line is bounded, whatever the pipe's buffering); a context manager that
    kills the process on exit. Arguments as :func:`run`'s."""

    def __init__(self, address: str, sessions: int, agents: int, seconds: float, stalled_agents: int = 0,
                 preset: str = "floor", token: str | None = None, frames: str = "json") -> None:
        command = [sys.executable, "-m", "hoi_controller.serve.loadgen", address, "--sessions", str(sessions),
                   "--agents", str(agents), "--seconds", str(seconds), "--stalled-agents", str(stalled_agents),
                   "--preset", preset, "--frames", frames]
        if token:
            command += ["--token", token]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
        self._lines: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, name="loadgen-reader", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self._lines.put(line.strip())
        self._lines.put("")  # the process ended

    def line(self, timeout: float) -> str:
        """The next line of output, or "" when none came within ``timeout`` s or the process ended."""
        try:
            return self._lines.get(timeout=timeout)
        except queue.Empty:
            return ""

    def expect(self, word: str, timeout: float) -> None:
        """Wait for the line ``word`` (``ready``, ``end``); RuntimeError with what came instead."""
        got = self.line(timeout)
        if got != word:
            raise RuntimeError(f"load clients: expected {word!r} within {timeout:.0f} s, got {got or 'nothing'!r}")

    def result(self, timeout: float = 120.0) -> dict:
        """The JSON record of the run (after ``end``)."""
        text = self.line(timeout)
        try:
            return json.loads(text)
        except ValueError:
            raise RuntimeError(f"load clients: no result within {timeout:.0f} s, got {text[:200]!r}") from None

    def __enter__(self) -> LoadClients:
        return self

    def __exit__(self, *exc) -> None:
        self.process.kill()
        self.process.wait()
        self._reader.join(timeout=5)  # the pipe ends with the process
        self.process.stdout.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m hoi_controller.serve.loadgen",
                                     description="Load a running hoi-serve with realtime sessions (module docstring).")
    parser.add_argument("address", help="the server's HOST:PORT")
    parser.add_argument("--sessions", type=int, default=32, help="realtime sessions")
    parser.add_argument("--agents", type=int, default=4, help="agents per session")
    parser.add_argument("--seconds", type=float, default=30.0, help="how long to receive after all are placed")
    parser.add_argument("--stalled-agents", type=int, default=0, help="agents of one more session that never reads "
                                                                       "(0: no such session)")
    parser.add_argument("--preset", default="floor", help="the scene preset every session uses")
    parser.add_argument("--token", help="the server's token, if it has one")
    parser.add_argument("--frames", choices=["json", "binary"], default="json",
                        help="how the realtime sessions ask for their frames")
    args = parser.parse_args(argv)
    if args.sessions < 1 or args.agents < 1 or args.seconds <= 0 or args.stalled_agents < 0:
        parser.error("--sessions and --agents must be at least 1, --seconds positive, --stalled-agents at least 0")
    result = asyncio.run(run(args.address, args.sessions, args.agents, args.seconds, args.stalled_agents,
                             args.preset, args.token, args.frames))
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
