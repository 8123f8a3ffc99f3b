"""``hoi-serve``: the protocol over a real loopback server on a tiny controller: sessions, step
mode equal to the engine run directly, errors naming the field, limits, token, metrics, scenes
from a store, the fuzz of 1,000 bad messages, and ``hoi-view``'s playback document."""

from __future__ import annotations

import json
import random
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from hoi_controller.serve.app import ServeError, check_bind
from hoi_controller.serve.cli import build_server
from hoi_controller.serve.protocol import Frame, schema_text
from hoi_controller.serve.sessions import ServeLimits
from tests.serve_support import dial, open_session, recv_json, running_server

REPO = Path(__file__).resolve().parents[1]
LIMITS = ServeLimits(max_message_bytes=64 << 10, max_mesh_bytes=16 << 10, max_scene_voxels=8 << 20,
                     max_agents_per_session=4, max_sessions=8, max_agents=24, send_queue_frames=20)


@pytest.fixture(scope="module")
def checkpoint(demo_store, tmp_path_factory) -> Path:
    from hoi_controller.data import load_stats
    from tests.test_rollout import save_policy

    return save_policy(tmp_path_factory.mktemp("serve-policy") / "tiny.pt", load_stats([str(demo_store)]))


@pytest.fixture(scope="module")
def server(checkpoint, demo_store):
    app = build_server(str(checkpoint), store=str(demo_store), limits=LIMITS)
    with running_server(app, ws_max_size=LIMITS.max_message_bytes + 1024) as (address, _):
        yield address


def get_json(url: str):
    return json.loads(urllib.request.urlopen(url, timeout=10).read())


def test_the_committed_json_schema_is_the_protocols():
    assert (REPO / "docs" / "serve-protocol.schema.json").read_text() == schema_text(), \
        "docs/serve-protocol.schema.json is stale: python -m hoi_controller.serve.protocol > it"


def test_a_realtime_session_gets_frames_of_its_own_agents_at_10_hz(server):
    from mob_builder.conventions import BODY_PARENTS

    with connect(f"ws://{server}/ws") as ws:
        ws.send(json.dumps({"type": "hello", "version": 1, "id": "h"}))
        welcome = recv_json(ws)
        assert welcome["type"] == "welcome" and welcome["id"] == "h" and welcome["version"] == 1
        assert welcome["joint_parents"] == list(BODY_PARENTS) and {"floor", "pillars"} <= set(welcome["presets"])
        ws.send(json.dumps({"type": "scene", "preset": "pillars"}))
        scene = recv_json(ws)
        assert scene["type"] == "scene_ready" and scene["shape"] == [240, 240, 52] and scene["unit"] == 0.05
        # the viewer's copy holds the pillars: solid cells well above the floor within 2.5 m + 0.2 of the centre
        cells = np.asarray(scene["view_cells"], dtype=float)
        centres = np.asarray(scene["view_origin"]) + (cells + 0.5) * scene["view_unit"]
        high = centres[centres[:, 2] > 1.0]
        assert len(high) and np.allclose(np.hypot(high[:, 0], high[:, 1]), 2.5, atol=0.45)
        with open_session(server, agents=2)[0]:  # a second session's agents are not ours
            ws.send(json.dumps({"type": "add_agents", "agents": [{"position": [0.5, 0.5, 0.0], "heading": 1.0}]}))
            mine = recv_json(ws)["agents"]
            frames, start = [], time.monotonic()
            while len(frames) < 8:
                message = json.loads(ws.recv(timeout=20))
                if message["type"] == "frame":
                    frames.append((time.monotonic(), Frame.model_validate(message)))
            assert all([a.id for a in f.agents] == mine for _, f in frames)
            pose = frames[-1][1].agents[0]
            assert np.asarray(pose.joints).shape == (22, 3) and np.asarray(pose.poses).shape == (22, 3)
            ticks = [f.tick for _, f in frames]
            assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)
            # 8 frames at 10 Hz: under 8 s even on a busy machine, and not a burst
            assert frames[-1][0] - start < 8.0 and frames[-1][0] - frames[0][0] > 0.3
            joints = np.asarray(frames[0][1].agents[0].joints)
            assert abs(joints[0, 0] - 0.5) < 0.3 and abs(joints[0, 1] - 0.5) < 0.3  # standing where it was put


def test_binary_frames_carry_the_json_frames_values(server):
    """Two realtime sessions on one server, one JSON and one binary: the binary one gets every
    frame as bytes holding its own agents, each tick's with the tick and time of the JSON
    session's frame (the values themselves: the round-trip test below)."""
    from hoi_controller.serve.binary import decode_binary_frame

    with connect(f"ws://{server}/ws") as binary, connect(f"ws://{server}/ws") as text:
        for hello in ({"mode": "step", "frames": "binary"}, {"frames": "msgpack"}):  # refused, the session goes on
            binary.send(json.dumps({"type": "hello", "version": 1, **hello}))
            assert recv_json(binary)["field"] == "frames"
        binary.send(json.dumps({"type": "hello", "version": 1, "frames": "binary"}))
        assert recv_json(binary)["frames"] == "binary"
        text.send(json.dumps({"type": "hello", "version": 1}))
        assert recv_json(text)["frames"] == "json"
        for ws in (binary, text):
            ws.send(json.dumps({"type": "scene", "preset": "floor"}))
            assert recv_json(ws, timeout=30)["type"] == "scene_ready"
        binary.send(json.dumps({"type": "add_agents", "agents": [{"position": [0.3, -0.2, 0.0], "heading": 0.5},
                                                                 {"position": [-0.4, 0.6, 0.0], "heading": 2.0}]}))
        mine = None
        while mine is None:  # the JSON replies stay text; frames already coming are bytes
            message = binary.recv(timeout=30)
            if isinstance(message, str):
                mine = json.loads(message)["agents"]
        text.send(json.dumps({"type": "add_agents", "agents": [{"position": [1.0, 1.0, 0.0], "heading": 0.0}]}))
        assert recv_json(text, timeout=30)["type"] == "agents_added"
        frames = []
        while len(frames) < 4:
            message = binary.recv(timeout=20)
            assert isinstance(message, bytes), message  # no JSON frame reaches a binary session
            frames.append(decode_binary_frame(message))
        got = frames[-1]
        assert got["ids"].tolist() == mine and got["joints"].shape == (2, 22, 3) and got["poses"].shape == (2, 22, 3)
        ticks = [f["tick"] for f in frames]
        assert ticks == sorted(set(ticks))
        assert np.allclose(frames[0]["joints"][:, 0, :2], [[0.3, -0.2], [-0.4, 0.6]], atol=0.3)  # where they were put
        json_frame = None
        while json_frame is None or json_frame.tick < got["tick"]:
            message = json.loads(text.recv(timeout=20))
            json_frame = Frame.model_validate(message) if message["type"] == "frame" else json_frame
        assert json_frame.tick == got["tick"] and abs(json_frame.t - got["t"]) < 1e-9
    assert len(json_frame.agents) == 1 and json_frame.agents[0].id not in mine


def test_binary_frames_round_trip_and_refuse_damage():
    from hoi_controller.serve.binary import AGENT_BYTES, HEADER, decode_binary_frame, encode_binary_frame
    from hoi_controller.serve.sessions import encode_frame
    from hoi_controller.trajectory import StepResult

    rng = np.random.default_rng(0)
    n = 5
    arrays = StepResult(ids=np.arange(10, 10 + n), t=np.zeros(n), joints=rng.normal(size=(n, 22, 3)).astype(np.float32),
                        poses=rng.normal(size=(n, 22, 3)).astype(np.float32),
                        trans=rng.normal(size=(n, 3)).astype(np.float32), reached=np.array([1, 0, 1, 0, 0], bool),
                        done=np.array([0, 0, 1, 0, 1], bool), goal_distance=rng.random(n).astype(np.float32),
                        penetration=np.array([0, 3, 0, 70000, 2**40]), goal_world=np.zeros((n, 5, 3)),
                        goal_mask=np.zeros((n, 5), bool))
    rows = np.array([4, 1, 3])
    data = encode_binary_frame(7, 0.7, arrays, rows)
    assert len(data) == HEADER.size + 3 * AGENT_BYTES == 24 + 3 * (8 + 12 + 264 + 264 + 4 + 4 + 1 + 1)
    got = decode_binary_frame(data)
    reference = json.loads(encode_frame(7, 0.7, arrays, rows))  # the JSON frame of the same rows
    assert got["tick"] == reference["tick"] == 7 and got["t"] == 0.7
    for key in ("trans", "joints", "poses", "goal_distance"):
        assert np.allclose(got[key], [a[key] for a in reference["agents"]], atol=1e-5), key
    for key in ("id", "reached", "done"):
        assert got["ids" if key == "id" else key].tolist() == [a[key] for a in reference["agents"]], key
    # a count past int32 is sent as 2**31 - 1 (row 4 holds 2**40)
    assert got["penetration"].tolist() == [min(a["penetration"], 2**31 - 1) for a in reference["agents"]]
    assert got["penetration"][0] == 2**31 - 1
    assert decode_binary_frame(encode_binary_frame(2**32 + 3, 0.0, arrays, np.array([4])))["tick"] == 3  # wraps
    for bad, message in ((data[:10], "shorter than its 24-byte header"), (b"JUNK" + data[4:], "not a binary frame"),
                         (data[:-1], "needs 1698 bytes, got 1697"), (data + b"\0", "needs 1698 bytes, got 1699"),
                         (data[:-1] + b"\x07", "done holds 7, not 0 or 1")):
        with pytest.raises(ValueError, match=message):
            decode_binary_frame(bad)


def test_step_mode_replays_the_engine_exactly(server, checkpoint):
    """A simulator's session: frames on demand equal the same commands on a local engine."""
    from hoi_controller.policy import load_policy
    from hoi_controller.rollout import RolloutEngine, standing_start
    from hoi_controller.serve.scenes import floor_scene

    ws, ids = open_session(server, agents=2, mode="step", spacing=1.5)
    with ws:
        ws.send(json.dumps({"type": "goal", "agent": ids[1], "root": [2.0, 1.0, 0.9], "radius": 0.3, "id": 5}))
        assert recv_json(ws) == {"type": "ack", "id": 5, "request": "goal"}
        ws.send(json.dumps({"type": "step", "steps": 3, "id": 6}))
        frames = [Frame.model_validate(recv_json(ws, skip=())) for _ in range(3)]
    assert [f.tick for f in frames] == [1, 2, 3] and all(f.id == 6 for f in frames)
    engine = RolloutEngine(load_policy(checkpoint), seed=0)
    local = engine.add_agents(standing_start([[-1.5, 0.0, 0.0], [0.0, 0.0, 0.0]], 0.0), floor_scene())
    mask = torch.zeros(1, 5, dtype=torch.bool)
    mask[0, 0] = True
    engine.set_goal(local[1:], torch.tensor([[[2.0, 1.0, 0.9]] * 5]), mask, radius=0.3)
    for frame in frames:
        result = engine.step()
        for row, pose in enumerate(frame.agents):
            np.testing.assert_allclose(pose.joints, result.joints[row].numpy(), atol=2e-5)
            np.testing.assert_allclose(pose.trans, result.trans[row].numpy(), atol=2e-5)
    assert not np.allclose(frames[0].agents[1].joints, frames[-1].agents[1].joints, atol=1e-3)  # it moved


@pytest.mark.parametrize("message, field", [
    ({"type": "goal", "agent": 0, "root": [1.0, float("nan"), 0.9]}, "root.1"),
    ({"type": "goal", "agent": 0}, ""),
    ({"type": "add_agents", "agents": [{"position": [0.0, 0.0]}]}, "agents.0.position"),
    ({"type": "add_agents", "agents": [{"position": [0.0, 0.0, 0.0], "speed": 3}]}, "agents.0.speed"),
    ({"type": "scene", "preset": "floor", "sequence": "x"}, ""),
    ({"type": "scene", "preset": "no-such-room"}, "preset"),
    ({"type": "scene", "sequence": "no-such-sequence"}, "sequence"),
    ({"type": "scene", "mesh": {"format": "obj", "data": "A" * 40000}}, "mesh.data"),
    ({"type": "step"}, "type"),
    ({"type": "hello", "version": 1}, "type"),
    ({"type": "teleport"}, "type"),
    ({"type": "goal", "agent": 99999, "root": [0.0, 0.0, 0.9]}, "agent"),
    ({"type": "remove_agents", "agents": [99999]}, "agents.0"),
])
def test_a_bad_frame_gets_an_error_naming_its_field_and_the_session_goes_on(server, message, field):
    ws, ids = open_session(server, agents=1)
    with ws:
        ws.send(json.dumps({**message, "id": 41}))  # json.dumps writes NaN, which the protocol must refuse
        error = recv_json(ws)
        assert error["type"] == "error" and error["field"] == field, error
        assert error["message"]
        ws.send(json.dumps({"type": "ping", "id": 42}))
        assert recv_json(ws) == {"type": "pong", "id": 42}


def test_scenes_from_the_servers_store_and_out_of_order_requests(server, demo_store):
    from mob_builder.store.reader import MobStore

    sequence_id = str(MobStore(str(demo_store)).table["sequence_id"][0])
    with connect(f"ws://{server}/ws") as ws:
        ws.send(json.dumps({"type": "scene", "preset": "floor"}))
        assert recv_json(ws)["field"] == "type"  # before hello
        ws.send(json.dumps({"type": "hello", "version": 2}))
        assert recv_json(ws)["field"] == "version"
        ws.send(json.dumps({"type": "hello", "version": 1}))
        assert recv_json(ws)["type"] == "welcome"
        ws.send(json.dumps({"type": "add_agents", "agents": [{"position": [0.0, 0.0, 0.0]}]}))
        assert recv_json(ws)["field"] == "type"  # before a scene
        ws.send(json.dumps({"type": "scene", "sequence": sequence_id}))
        scene = recv_json(ws, timeout=30)
        assert scene["type"] == "scene_ready" and scene["name"] == sequence_id


def test_limits_agents_and_sessions(server):
    ws, _ = open_session(server, agents=3)
    with ws:
        ws.send(json.dumps({"type": "add_agents", "agents": [{"position": [1.0, 1.0, 0.0]}] * 2}))
        assert recv_json(ws)["field"] == "agents"  # 3 + 2 > 4 per session
    opened = []
    try:
        refused = None
        for _ in range(LIMITS.max_sessions + 1):
            ws = dial(server)
            opened.append(ws)
            try:
                ws.send(json.dumps({"type": "ping"}))
                recv_json(ws)
            except ConnectionClosed as exc:
                refused = exc
                break
        assert refused is not None and refused.rcvd.code == 1013
    finally:
        for ws in opened:
            ws.close()


def test_non_loopback_binds_need_a_token_and_the_token_is_checked(checkpoint):
    with pytest.raises(ServeError, match="token"):
        check_bind("0.0.0.0", None)
    check_bind("127.0.0.1", None)
    check_bind("0.0.0.0", "s3cret")
    app = build_server(str(checkpoint), token="s3cret", limits=LIMITS)
    with running_server(app) as (address, _):
        for query in ("", "?token=wrong"):
            with pytest.raises(InvalidStatus) as refused:
                connect(f"ws://{address}/ws{query}")
            assert refused.value.response.status_code == 403
        with pytest.raises(urllib.error.HTTPError) as denied:
            urllib.request.urlopen(f"http://{address}/metrics", timeout=10)
        assert denied.value.code == 401
        with connect(f"ws://{address}/ws?token=s3cret") as ws:
            ws.send(json.dumps({"type": "hello", "version": 1}))
            assert recv_json(ws)["type"] == "welcome"
        assert get_json(f"http://{address}/metrics?format=json&token=s3cret")["sessions"] >= 0


def fuzz_messages(rng: random.Random, count: int, oversized: int):
    """``count`` bad frames: random bytes, truncated and mangled valid frames, wrong types and
    values, out-of-order requests and ``oversized`` ones over the message limit."""
    valid = [
        {"type": "hello", "version": 1}, {"type": "scene", "preset": "floor"},
        {"type": "add_agents", "agents": [{"position": [0.0, 0.0, 0.0], "heading": 0.5}]},
        {"type": "goal", "agent": 0, "root": [1.0, 1.0, 0.9]}, {"type": "step", "steps": 2},
        {"type": "clear_goal", "agents": [0]}, {"type": "remove_agents", "agents": [3]},
        {"type": "scene", "mesh": {"format": "stl", "data": "c29saWQ="}},
    ]
    junk = [None, True, -1, 2**70, 1e308, "x" * 300, [], {}, [[1, 2]], {"a": {"b": []}}, "NaN", -0.0]
    out = []
    for i in range(count):
        kind = i % 6
        base = json.dumps(rng.choice(valid))
        if i < oversized:  # over the protocol's limit (an error frame) or the transport's too (a close)
            pad = LIMITS.max_message_bytes + 10 if i % 2 else 4 * LIMITS.max_message_bytes
            out.append(("oversized", json.dumps({"type": "ping", "pad": "z" * pad})))
        elif kind == 0:
            out.append(("bytes", bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))))
        elif kind == 1:
            out.append(("truncated", base[: rng.randrange(1, len(base))]))
        elif kind == 2:
            message = json.loads(base)
            key = rng.choice(list(message) + ["extra", "id"])
            message[key] = rng.choice(junk)
            out.append(("mangled", json.dumps(message)))
        elif kind == 3:
            out.append(("not an object", json.dumps(rng.choice(junk + [[base]]))))
        elif kind == 4:
            out.append(("deep", "[" * rng.randrange(100, 3000)))
        else:
            out.append(("valid or out of order", base))
    return out


def test_fuzz_1000_bad_messages_each_answered_while_others_are_served(server):
    """Every fuzz frame gets an error frame (or a reply, or a close for the oversized); the server
    keeps serving a well-behaved session throughout."""
    watcher, _ = open_session(server, agents=1)
    gaps, stop = [], threading.Event()

    def watch():
        last = time.monotonic()
        while not stop.is_set():
            try:
                message = json.loads(watcher.recv(timeout=5))
            except TimeoutError:
                gaps.append(5.0)
                continue
            if message["type"] == "frame":
                now = time.monotonic()
                gaps.append(now - last)
                last = now

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    rng = random.Random(0)
    answered, closes, kinds = 0, 0, {}
    ws = None
    try:
        for kind, text in fuzz_messages(rng, 1000, oversized=10):
            if ws is None:
                ws = dial(server)
                if rng.random() < 0.7:  # most fuzz sessions said hello, so frames reach deeper checks
                    ws.send(json.dumps({"type": "hello", "version": 1}))
                    recv_json(ws)
            try:
                ws.send(text)
                reply = recv_json(ws, timeout=20)
                assert reply["type"] in ("error", "welcome", "scene_ready", "agents_added", "agents_removed", "ack",
                                         "pong"), reply
                if kind == "oversized":
                    assert reply["field"] == "" and "limit" in reply["message"], reply
                if kind not in ("valid or out of order", "mangled"):  # a mangled frame may still be valid
                    assert reply["type"] == "error" and isinstance(reply["message"], str), (kind, text[:80], reply)
                answered += 1
            except ConnectionClosed as exc:
                assert kind == "oversized" and exc.rcvd is not None and exc.rcvd.code == 1009, (kind, exc)
                closes += 1
                ws.close()
                ws = None
            kinds[kind] = kinds.get(kind, 0) + 1
    finally:
        if ws is not None:
            ws.close()
        stop.set()
        thread.join(timeout=10)
        watcher.close()
    assert answered + closes == 1000 and closes == 5, kinds
    assert get_json(f"http://{server}/healthz")["ok"]
    assert len(gaps) > 10 and max(gaps) < 3.0, f"the well-behaved session waited {max(gaps):.1f} s for a frame"


def test_healthz_and_metrics(server):
    health = get_json(f"http://{server}/healthz")
    assert health["ok"] and health["mode"] == "serve"
    with open_session(server, agents=2)[0] as ws:
        recv_json(ws, skip=())  # a frame: a step ran
        metrics = get_json(f"http://{server}/metrics?format=json")
        text = urllib.request.urlopen(f"http://{server}/metrics", timeout=10).read().decode()
    assert metrics["sessions"] >= 1 and metrics["agents"] >= 2 and metrics["steps"] >= 1
    assert metrics["step_latency"]["p50_ms"] > 0 and metrics["step_latency"]["p99_ms"] >= metrics["step_latency"][
        "p50_ms"]
    assert "hoi_serve_dropped_clients " in text and "hoi_serve_step_latency_p99_ms " in text


def test_hoi_view_plays_a_generated_motion_back(checkpoint, tmp_path):
    from hoi_controller.policy import load_policy
    from hoi_controller.rollout import RolloutEngine, standing_start
    from hoi_controller.serve.app import create_app
    from hoi_controller.serve.playback import PlaybackError, load_playback
    from hoi_controller.serve.scenes import floor_scene
    from hoi_controller.trajectory import write_motion

    engine = RolloutEngine(load_policy(checkpoint), seed=0)
    engine.add_agents(standing_start([0.3, -0.2, 0.0], 0.0), floor_scene())
    trajectory = engine.run(1.0, progress=False)
    path = write_motion(tmp_path / "motion.npz", trajectory.to_motion(0, fps=30))
    data = load_playback(path, "pillars")
    joints = np.asarray(data["joints"])
    assert data["fps"] == 30.0 and joints.shape[1:] == (22, 3) and len(joints) >= 28
    # the mannequin posed from the file follows the engine's agent (every third 30 fps frame is a step)
    steps = trajectory.joints[0, :, 0]
    assert np.abs(joints[::3][: len(steps), 0] - steps[: len(joints[::3])]).max() < 0.05
    assert data["scene"]["name"] == "pillars"
    with pytest.raises(PlaybackError, match="no such"):
        load_playback(tmp_path / "missing.npz")
    with running_server(create_app(None, playback=data)) as (address, _):
        assert get_json(f"http://{address}/healthz")["mode"] == "view"
        assert get_json(f"http://{address}/playback.json")["joints"] == data["joints"]
