"""The soak test's clients, in a process of their own (``python -m tests.soak_clients``), as a
game engine or a web page would be: their frame parsing must not take the server's GIL.

``python -m tests.soak_clients HOST:PORT SESSIONS AGENTS SECONDS STALLED_AGENTS`` opens SESSIONS
realtime sessions of AGENTS agents on the ``floor`` preset and prints ``ready`` once all of them
have their agents; it then opens one more session of STALLED_AGENTS agents whose socket is never
read (a tiny receive buffer: the server's writes back up until it drops the client), waits
SECONDS, prints ``end``, and last one JSON line: per session the ticks of the frames it received
between ``ready`` and ``end``, and the stalled session's close code and reason. Every wait is
bounded; a session that fails prints its error in the JSON instead of hanging.
"""

from __future__ import annotations

import asyncio
import json
import socket
import sys
import time

OPEN_SECONDS = 120  # the handshake of one session, on a machine busy serving the others
DRAIN_SECONDS = 20  # the stalled client reads what reached it after the run, at most this long


async def session(address: str, index: int, agents: int, record: dict, stop: asyncio.Event,
                  stall: bool = False) -> None:
    from websockets.asyncio.client import connect

    sock = None
    if stall:  # tiny kernel buffers, and the client library reads at most one frame ahead
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        host, port = address.rsplit(":", 1)
        sock.connect((host, int(port)))
    async with connect(f"ws://{address}/ws", sock=sock, max_size=None, max_queue=1 if stall else 64,
                       open_timeout=OPEN_SECONDS, close_timeout=5) as ws:
        async def ask(message: dict) -> dict:
            await ws.send(json.dumps(message))
            while True:
                reply = json.loads(await asyncio.wait_for(ws.recv(), OPEN_SECONDS))
                if reply["type"] != "frame":
                    if reply["type"] == "error":
                        raise RuntimeError(f"session {index}: {reply}")
                    return reply

        await ask({"type": "hello", "version": 1})
        await ask({"type": "scene", "preset": "floor"})
        x, y = index % 8 - 3.5, index // 8 - 2.0
        await ask({"type": "add_agents", "agents": [
            {"position": [x + 0.25 * k, y, 0.0], "heading": 0.0} for k in range(agents)]})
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
            if text.startswith('{"type":"frame"') and record["window"]:
                ticks.append(json.loads(text)["tick"])


async def soak(address: str, sessions: int, agents: int, seconds: float, stalled_agents: int) -> dict:
    record: dict = {"ready": set(), "ticks": {}, "window": False, "errors": []}
    stop = asyncio.Event()

    async def guarded(*args, **kwargs):
        try:
            await session(*args, **kwargs)
        except Exception as exc:  # reported, never hung on
            record["errors"].append(f"{type(exc).__name__}: {exc}")

    tasks = [asyncio.create_task(guarded(address, i, agents, record, stop)) for i in range(sessions)]
    deadline = time.monotonic() + OPEN_SECONDS * 2
    while len(record["ready"]) < sessions and time.monotonic() < deadline and not record["errors"]:
        await asyncio.sleep(0.05)
    if len(record["ready"]) == sessions:
        record["window"] = True
        print("ready", flush=True)
        tasks.append(asyncio.create_task(guarded(address, sessions, stalled_agents, record, stop, stall=True)))
        await asyncio.sleep(seconds)
        record["window"] = False
        print("end", flush=True)
    stop.set()
    await asyncio.wait_for(asyncio.gather(*tasks), DRAIN_SECONDS + 30)
    return {"ticks": record["ticks"], "close": record.get("close"), "errors": record["errors"],
            "ready": len(record["ready"])}


def main(argv: list[str]) -> None:
    address, sessions, agents, seconds, stalled = argv
    result = asyncio.run(soak(address, int(sessions), int(agents), float(seconds), int(stalled)))
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
