"""Sessions of ``hoi-serve``: one per WebSocket, with its scene, agents, limits and send queue.

A :class:`Session` never blocks the server on its client: everything sent to it goes through a
bounded queue (:attr:`ServeLimits.send_queue_frames` frames, 2 s of 10 Hz frames by default)
drained by the session's own sender task; when the queue is full the client is too slow and is
dropped with close code 1008 and a reason saying so. :class:`SessionManager` holds the sessions,
turns client frames into engine calls (on the ticker's engine thread) and fans each tick's
step out to the realtime sessions.

Realtime sessions share the ticker's engine (one batched step for all of them); a ``step``-mode
session has an engine of its own on the same policy, stepped only when its client asks.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
import uuid
from dataclasses import asdict, dataclass
from typing import Awaitable, Callable

import numpy as np
import orjson
import torch

from hoi_controller.serve.binary import encode_binary_frame
from hoi_controller.serve.protocol import (
    GOAL_PART_NAMES,
    PROTOCOL_VERSION,
    AddAgents,
    ClearGoal,
    Goal,
    Hello,
    Limits,
    Ping,
    ProtocolError,
    RemoveAgents,
    SetScene,
    Step,
    parse_client,
)
from hoi_controller.serve.scenes import SceneCatalog, scene_view
from hoi_controller.serve.ticker import Ticker
from hoi_controller.trajectory import StepResult
from mob_builder.conventions import BODY_JOINT_NAMES, BODY_PARENTS
from mob_builder.errors import MobError

log = logging.getLogger("hoi_controller.serve")

#: WebSocket close codes the server uses.
CLOSE_POLICY = 1008  # too slow, bad token
CLOSE_TRY_LATER = 1013  # server full


@dataclass(frozen=True)
class ServeLimits:
    """Bounds on what clients may ask of the server (bytes, voxels, counts)."""

    max_message_bytes: int = 12 << 20  # one client frame (a mesh upload is the largest)
    max_mesh_bytes: int = 8 << 20  # an uploaded mesh file, decoded
    max_scene_voxels: int = 64 << 20  # one scene volume
    max_agents_per_session: int = 64
    max_sessions: int = 64
    max_agents: int = 4096  # all sessions together
    send_queue_frames: int = 20  # frames waiting for a client before it is dropped
    stall_seconds: float = 3.0  # ... or one send blocked this long while frames wait
    send_buffer_bytes: int = 256 << 10  # kernel send buffer per connection (SO_SNDBUF), so stalls show soon

    def as_protocol(self) -> Limits:
        return Limits(**asdict(self))


def encode_frame(tick: int, t: float, arrays: StepResult, rows: np.ndarray) -> str:
    """The ``frame`` message (JSON text) of the agents at ``rows`` of one step.

    Numbers are rounded to 5 decimals (10 µm, 1e-5 rad) and written by orjson straight from the
    numpy arrays: the fan-out of a tick of 128 agents is one of the costs every tick pays on the
    event loop, and the standard library's encoder spends most of it making a Python float per number.
    """
    def rounded(x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.round(x[rows].astype(np.float64), 5))

    trans, joints, poses = rounded(arrays.trans), rounded(arrays.joints), rounded(arrays.poses)
    agents = [{"id": int(i), "trans": tr, "joints": jo, "poses": po, "reached": bool(re), "done": bool(do),
               "goal_distance": round(float(gd), 5), "penetration": int(pe)}
              for i, tr, jo, po, re, do, gd, pe in zip(
                  arrays.ids[rows].tolist(), trans, joints, poses, arrays.reached[rows], arrays.done[rows],
                  arrays.goal_distance[rows], arrays.penetration[rows])]
    return orjson.dumps({"type": "frame", "tick": int(tick), "t": round(float(t), 4), "agents": agents},
                        option=orjson.OPT_SERIALIZE_NUMPY).decode()


def _dump(message: dict) -> str:
    return json.dumps({k: v for k, v in message.items() if v is not None or k == "id"}, separators=(",", ":"))


def _peek(text: str | bytes) -> tuple[str | None, object]:
    """``type`` and ``id`` of a frame that failed validation, when it is a JSON object that has them."""
    try:
        message = json.loads(text)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None, None
    if not isinstance(message, dict):
        return None, None
    kind, rid = message.get("type"), message.get("id")
    kind = kind if isinstance(kind, str) and len(kind) <= 32 else None
    rid = rid if (isinstance(rid, int) and not isinstance(rid, bool) and abs(rid) <= 2**53) or (
        isinstance(rid, str) and len(rid) <= 64) else None
    return kind, rid


class Session:
    """One client: its send queue and sender task, state, agents and (step mode) engine.

    ``send(message)`` (text, or bytes for binary frames) / ``close(code, reason)`` are the
    transport's coroutines (the WebSocket's).
    """

    def __init__(self, manager: SessionManager, send: Callable[[str | bytes], Awaitable],
                 close: Callable[[int, str], Awaitable],
                 peer: str = "") -> None:
        self.manager, self._send, self._close, self.peer = manager, send, close, peer
        self.id = uuid.uuid4().hex[:12]
        self.queue: asyncio.Queue[str | bytes] = asyncio.Queue(maxsize=manager.limits.send_queue_frames)
        self.mode: str | None = None  # None until hello
        self.frames = "json"  # or "binary": realtime frames as hoi_controller.serve.binary bytes
        self.scene = None
        self.agents: list[int] = []
        self.engine = None  # step mode only
        self.steps = 0
        self.first_step: int | None = None  # realtime: the server step count when its first agents came
        self.closing: str | None = None
        self.sending_since: float | None = None  # monotonic time the current send began
        self.lock = asyncio.Lock()  # one engine-changing request of this session at a time
        self.sender = asyncio.create_task(self._drain())

    async def _drain(self) -> None:
        try:
            while True:
                text = await self.queue.get()
                self.sending_since = time.monotonic()
                await self._send(text)
                self.sending_since = None
        except asyncio.CancelledError:
            raise
        except Exception:  # the transport is gone: the receive loop ends the session
            pass

    def offer(self, text: str | bytes) -> bool:
        """Queue ``text`` (or a binary frame) for the client without waiting; a full queue drops the client."""
        if self.closing:
            return False
        stalled = self.sending_since is not None and time.monotonic() - self.sending_since
        if stalled and stalled > self.manager.limits.stall_seconds:
            self.drop(f"client too slow: one frame unsent for {stalled:.1f} s")
            return False
        try:
            self.queue.put_nowait(text)
            return True
        except asyncio.QueueFull:
            self.drop(f"client too slow: {self.queue.maxsize} frames unsent")
            return False

    def drop(self, reason: str, code: int = CLOSE_POLICY) -> None:
        """Close the session from the server side with ``reason`` (once)."""
        if self.closing:
            return
        self.closing = reason
        if code == CLOSE_POLICY and reason.startswith("client too slow"):
            self.manager.ticker.metrics.dropped_clients += 1
        log.warning("session %s (%s) dropped: %s", self.id, self.peer, reason)
        asyncio.get_running_loop().create_task(self._shutdown(code, reason))

    async def _shutdown(self, code: int, reason: str) -> None:
        self.sender.cancel()
        await self.manager.close(self)  # its agents leave the engine now, not when the socket ends
        try:  # its own task: a stalled client's close frame waits for it alone (uvicorn times it out)
            await self._close(code, reason[:120])
        except Exception:
            pass

    def error(self, field: str, message: str, request=None, request_id=None) -> None:
        self.manager.ticker.metrics.errors_sent += 1
        self.offer(_dump({"type": "error", "id": request_id, "field": field, "message": message,
                          "request": request}))


class SessionManager:
    """The sessions of one server, its scene catalog, limits and ticker."""

    def __init__(self, ticker: Ticker, catalog: SceneCatalog, limits: ServeLimits) -> None:
        self.ticker, self.catalog, self.limits = ticker, catalog, limits
        self.sessions: dict[str, Session] = {}
        self.owner: dict[int, Session] = {}  # realtime engine agent id -> session
        # id(scene) -> its viewer copy, only of scenes a live session has or the catalog caches
        self._views: dict[int, dict] = {}
        self._reserved = 0  # agents being added (awaiting the engine), counted against max_agents
        ticker.on_step = self.on_step
        ticker.on_error = self.on_tick_error

    # --- bookkeeping -------------------------------------------------------------------------

    @property
    def agent_count(self) -> int:
        return sum(len(s.agents) for s in self.sessions.values())

    def open(self, send, close, peer: str = "") -> Session | None:
        """A new session, or None (after closing with 1013) when the server is full."""
        if len(self.sessions) >= self.limits.max_sessions:
            return None
        session = Session(self, send, close, peer)
        self.sessions[session.id] = session
        self.ticker.metrics.sessions_opened += 1
        return session

    async def close(self, session: Session) -> None:
        """Forget ``session`` and take its agents out of their engine."""
        self.sessions.pop(session.id, None)
        session.sender.cancel()
        async with session.lock:
            if session.agents:
                ids = list(session.agents)
                session.agents.clear()
                if session.mode == "realtime":
                    for i in ids:
                        self.owner.pop(i, None)
                    self.ticker.realtime_agents -= len(ids)
                    await self.ticker.call(self.ticker.engine.remove_agents, torch.tensor(ids))
            session.engine = None
            session.scene = None
        self._prune_views()

    def _prune_views(self) -> None:
        """Forget the viewer copies (and so the scenes) no live session holds and the catalog does not cache."""
        keep = {id(s.scene) for s in self.sessions.values() if s.scene is not None}
        keep |= {id(scene) for scene in self.catalog._cache.values()}
        for key in [k for k in self._views if k not in keep]:
            del self._views[key]

    def on_tick_error(self, message: str) -> None:
        """The realtime step keeps failing: tell every realtime session that has agents."""
        for session in list(self.sessions.values()):
            if session.mode == "realtime" and session.agents and not session.closing:
                session.error("", message, "tick")

    def on_step(self, arrays: StepResult, tick: int) -> None:
        """Fan one realtime step out: each session gets the rows of its own agents."""
        if not len(arrays.ids):
            return
        owners = [self.owner.get(int(i)) for i in arrays.ids.tolist()]
        rows: dict[str, list[int]] = {}
        for row, owner in enumerate(owners):
            if owner is not None:
                rows.setdefault(owner.id, []).append(row)
        t = tick / self.ticker.hz
        for session_id, picked in rows.items():
            session = self.sessions.get(session_id)
            if session is not None and not session.closing:
                encode = encode_binary_frame if session.frames == "binary" else encode_frame
                session.offer(encode(tick, t, arrays, np.asarray(picked)))

    # --- messages ----------------------------------------------------------------------------

    async def handle(self, session: Session, text: str | bytes) -> None:
        """Act on one client frame; every failure is an ``error`` frame to this session only."""
        request, request_id = None, None
        try:
            if len(text) > self.limits.max_message_bytes:
                raise ProtocolError("", f"message of {len(text):,} bytes is over the {self.limits.max_message_bytes:,}"
                                    "-byte limit")
            message = parse_client(text)
            request, request_id = message.type, message.id
            await self._dispatch(session, message)
        except ProtocolError as exc:
            if request is None:  # unparsed: still echo its type and id where they can be read
                request, request_id = _peek(text)
            session.error(exc.field, exc.message, request, request_id)
        except (MobError, ValueError, IndexError, KeyError) as exc:  # the engine refused it
            session.error("", f"{type(exc).__name__}: {exc}", request, request_id)
        except Exception as exc:  # never let one session's frame take down the server
            log.exception("session %s: %s failed", session.id, request)
            session.error("", f"internal error ({type(exc).__name__})", request, request_id)

    async def _dispatch(self, session: Session, message) -> None:
        if isinstance(message, Hello):
            return self._hello(session, message)
        if session.mode is None:
            raise ProtocolError("type", f"out of order: {message.type!r} before 'hello'")
        if isinstance(message, Ping):
            session.offer(_dump({"type": "pong", "id": message.id}))
            return
        async with session.lock:
            if isinstance(message, SetScene):
                await self._scene(session, message)
            elif isinstance(message, AddAgents):
                await self._add(session, message)
            elif isinstance(message, RemoveAgents):
                await self._remove(session, message)
            elif isinstance(message, Goal):
                await self._goal(session, message)
            elif isinstance(message, ClearGoal):
                await self._clear(session, message)
            elif isinstance(message, Step):
                await self._step(session, message)

    def _hello(self, session: Session, message: Hello) -> None:
        if session.mode is not None:
            raise ProtocolError("type", "out of order: 'hello' was already received")
        if message.version != PROTOCOL_VERSION:
            raise ProtocolError("version", f"protocol version {message.version} is not served; this server speaks "
                                f"{PROTOCOL_VERSION}")
        if message.frames == "binary" and message.mode != "realtime":
            raise ProtocolError("frames", "binary frames are for realtime sessions; a step session's frames "
                                "answer its requests in JSON")
        session.mode, session.frames = message.mode, message.frames
        session.offer(_dump({
            "type": "welcome", "id": message.id, "version": PROTOCOL_VERSION, "session": session.id,
            "mode": message.mode, "frames": message.frames, "tick_hz": self.ticker.hz,
            "presets": self.catalog.presets(),
            "joint_names": list(BODY_JOINT_NAMES), "joint_parents": list(BODY_PARENTS),
            "limits": self.limits.as_protocol().model_dump()}))

    def _engine_of(self, session: Session):
        """The engine ``session``'s agents live in (made on first use for step mode)."""
        if session.mode == "realtime":
            return self.ticker.engine
        if session.engine is None:
            session.engine = self.ticker.backend.make_engine()
        return session.engine

    def _view(self, scene) -> dict:
        key = id(scene)
        view = self._views.get(key)
        if view is None or view.get("_scene") is not scene:
            view = dict(scene_view(scene), _scene=scene)
            self._views[key] = view
        return view

    async def _scene(self, session: Session, message: SetScene) -> None:
        scene = await asyncio.to_thread(self.catalog.resolve, message)
        view = await asyncio.to_thread(self._view, scene)
        if session.agents:
            ids = torch.tensor(session.agents)
            await self.ticker.call(lambda: self._engine_of(session).set_scene(ids, scene))
        session.scene = scene
        self._prune_views()
        session.offer(_dump({"type": "scene_ready", "id": message.id,
                             **{k: v for k, v in view.items() if not k.startswith("_")}}))

    def _own(self, session: Session, ids: list[int], field: str) -> None:
        mine = set(session.agents)
        for n, i in enumerate(ids):
            if i not in mine:
                raise ProtocolError(f"{field}.{n}" if field == "agents" else field, f"agent {i} is not in this session")

    async def _add(self, session: Session, message: AddAgents) -> None:
        if session.scene is None:
            raise ProtocolError("type", "out of order: 'add_agents' before a 'scene'")
        n = len(message.agents)
        if len(session.agents) + n > self.limits.max_agents_per_session:
            raise ProtocolError("agents", f"{len(session.agents)} + {n} agents is over the "
                                f"{self.limits.max_agents_per_session} a session may have")
        held = self.agent_count + self._reserved
        if held + n > self.limits.max_agents:
            raise ProtocolError("agents", f"the server holds {held} agents; {n} more is over its "
                                f"limit of {self.limits.max_agents}")
        positions = np.asarray([a.position for a in message.agents], dtype=np.float64)
        headings = np.asarray([a.heading for a in message.agents], dtype=np.float64)
        scene = session.scene
        # a dynamic scene's clock is the session's: agents joining later start at its current time
        if session.mode == "realtime":
            if session.first_step is None:
                session.first_step = self.ticker.metrics.steps
            start_time = (self.ticker.metrics.steps - session.first_step) / self.ticker.hz
        else:
            start_time = session.steps / self.ticker.hz

        def add():
            start = self.ticker.backend.standing_start(positions, headings)
            return self._engine_of(session).add_agents(start, scene, start_time=start_time)

        # reserved while the engine adds them: other sessions' adds meanwhile count these too
        self._reserved += n
        try:
            ids = [int(i) for i in torch.as_tensor(await self.ticker.call(add)).tolist()]
            session.agents += ids
        finally:
            self._reserved -= n
        if session.mode == "realtime":
            for i in ids:
                self.owner[i] = session
            self.ticker.realtime_agents += len(ids)
        session.offer(_dump({"type": "agents_added", "id": message.id, "agents": ids}))

    async def _remove(self, session: Session, message: RemoveAgents) -> None:
        self._own(session, message.agents, "agents")
        ids = list(dict.fromkeys(message.agents))
        await self.ticker.call(self._engine_of(session).remove_agents, torch.tensor(ids))
        gone = set(ids)
        session.agents = [i for i in session.agents if i not in gone]
        if session.mode == "realtime":
            for i in ids:
                self.owner.pop(i, None)
            self.ticker.realtime_agents -= len(ids)
        session.offer(_dump({"type": "agents_removed", "id": message.id, "agents": ids}))

    async def _goal(self, session: Session, message: Goal) -> None:
        self._own(session, [message.agent], "agent")
        engine = self._engine_of(session)
        ids = torch.tensor([message.agent])
        if message.waypoints is not None:
            points = torch.tensor(message.waypoints, dtype=torch.float32)
            await self.ticker.call(lambda: engine.set_waypoints(message.agent, points, message.radius))
        else:
            targets = torch.zeros(1, len(GOAL_PART_NAMES), 3)
            mask = torch.zeros(1, len(GOAL_PART_NAMES), dtype=torch.bool)
            for k, name in enumerate(GOAL_PART_NAMES):
                value = getattr(message, name)
                if value is not None:
                    targets[0, k] = torch.tensor(value)
                    mask[0, k] = True
            await self.ticker.call(lambda: engine.set_goal(ids, targets, mask, radius=message.radius))
        session.offer(_dump({"type": "ack", "id": message.id, "request": "goal"}))

    async def _clear(self, session: Session, message: ClearGoal) -> None:
        self._own(session, message.agents, "agents")
        engine = self._engine_of(session)
        await self.ticker.call(engine.clear_goal, torch.tensor(message.agents))
        session.offer(_dump({"type": "ack", "id": message.id, "request": "clear_goal"}))

    async def _step(self, session: Session, message: Step) -> None:
        if session.mode != "step":
            raise ProtocolError("type", "out of order: 'step' in a realtime session (say hello with mode 'step')")
        if not session.agents:
            raise ProtocolError("type", "out of order: 'step' before 'add_agents'")
        engine = self._engine_of(session)
        for _ in range(message.steps):
            arrays = await self.ticker.call(lambda: engine.step().numpy())
            session.steps += 1
            text = encode_frame(session.steps, session.steps / self.ticker.hz, arrays, np.arange(len(arrays.ids)))
            if message.id is not None:
                text = text[:-1] + f',"id":{json.dumps(message.id)}}}'
            if not session.offer(text):
                return
