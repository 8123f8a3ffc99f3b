"""The ``hoi-serve`` WebSocket protocol: JSON messages validated with pydantic, versioned.

Every frame is one JSON object with a ``type`` (but the binary ``frame`` messages a realtime
session may ask for, :mod:`hoi_controller.serve.binary`). A client sends :data:`ClientMessage` frames
(``hello`` first, then ``scene``, ``add_agents``, ``goal`` ... in any order the session's state
allows); the server answers with :data:`ServerMessage` frames. A frame may carry ``id`` (any
client-chosen integer or string up to 64 characters); the reply to it echoes that ``id``.

Units and frames: world right-handed, z up, metres, seconds. Poses in ``frame`` messages are per
agent: ``trans [3]`` (SMPL-H translation: pelvis minus the body's J0), ``joints [22][3]`` world
positions in SMPL's body-joint order, ``poses [22][3]`` axis-angle (root global), at the
controller's 10 Hz. A realtime session may ask for its frames as binary messages of
little-endian arrays instead (``hello`` ``frames: "binary"``, :mod:`hoi_controller.serve.binary`).

A bad frame is answered by an ``error`` frame naming the field (``field``, dotted path into the
message, e.g. ``agents.0.position``) and the problem; it never closes another session. The JSON
Schema of both directions is :func:`json_schema` (``python -m hoi_controller.serve.protocol``
prints it; ``docs/serve-protocol.schema.json`` is that output).
"""

from __future__ import annotations

import json
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

#: Version of this protocol. A client's ``hello`` names the version it speaks; another is refused.
PROTOCOL_VERSION = 1

#: Longest string a client may send in a name-like field (preset, sequence id, request id).
MAX_NAME = 200

#: Finest voxel edge (m) an uploaded mesh may ask for: the controller's canonical occupancy tests
#: ``(25 * ceil(0.08 / unit) + 1)^3`` points per agent per step, so finer scenes would stall the
#: engine every session shares (the engine refuses them too).
MIN_MESH_UNIT = 0.02

Finite = Annotated[float, Field(allow_inf_nan=False)]
Coord = Annotated[Finite, Field(ge=-1e4, le=1e4)]
Point = Annotated[list[Coord], Field(min_length=3, max_length=3)]
RequestId = Union[Annotated[int, Field(ge=-(2**53), le=2**53)], Annotated[str, Field(max_length=64)], None]


class _Message(BaseModel):
    # strict: no coercion (true is not 1, "2" is not 2); JSON integers still pass as floats
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    id: RequestId = None


# --- client -> server ------------------------------------------------------------------------


class Hello(_Message):
    """Opens the session: the protocol ``version`` the client speaks and how it is driven:
    ``realtime`` (the server steps every 100 ms and pushes a ``frame`` each tick) or ``step``
    (the session's agents move only when the client sends ``step``, as a simulator does).
    ``frames``: ``json`` (default), or ``binary`` (realtime only): each tick's frame as one binary
    message of little-endian arrays (:mod:`hoi_controller.serve.binary`), for many agents."""

    type: Literal["hello"]
    version: int
    mode: Literal["realtime", "step"] = "realtime"
    frames: Literal["json", "binary"] = "json"


class MeshUpload(BaseModel):
    """A mesh file sent inline: ``format`` (file suffix), ``data`` base64 of the file's bytes."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    format: Literal["obj", "ply", "stl", "off", "glb"]
    data: str = Field(min_length=1)
    unit: Annotated[Finite, Field(ge=MIN_MESH_UNIT, le=1.0)] = 0.04  # voxel edge (m) of the scene made from it


class SetScene(_Message):
    """The session's scene: exactly one of a server ``preset`` name, a ``sequence`` id of a store
    the server was started with, or an uploaded ``mesh``. Agents already placed keep moving in
    the new scene from the next step."""

    type: Literal["scene"]
    preset: Annotated[str, Field(min_length=1, max_length=MAX_NAME)] | None = None
    sequence: Annotated[str, Field(min_length=1, max_length=MAX_NAME)] | None = None
    mesh: MeshUpload | None = None

    @model_validator(mode="after")
    def _one_source(self):
        given = [name for name in ("preset", "sequence", "mesh") if getattr(self, name) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of preset, sequence, mesh (got {given or 'none'})")
        return self


class AgentSpec(BaseModel):
    """One agent's start: standing at ``position [3]`` (m; z is the floor height under it)
    facing ``heading`` (rad about z, 0 = +x)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    position: Point
    heading: Annotated[Finite, Field(ge=-100.0, le=100.0)] = 0.0


class AddAgents(_Message):
    """Place agents in the session's scene; the reply is ``agents_added`` with their ids."""

    type: Literal["add_agents"]
    agents: Annotated[list[AgentSpec], Field(min_length=1, max_length=1024)]


class RemoveAgents(_Message):
    type: Literal["remove_agents"]
    agents: Annotated[list[int], Field(min_length=1, max_length=1024)]


#: Goal parts in the engine's order (root, left wrist, right wrist, left foot, right foot).
GOAL_PART_NAMES = ("root", "left_wrist", "right_wrist", "left_foot", "right_foot")


class Goal(_Message):
    """Steer one agent: targets (world m) for any of the goal parts, or ``waypoints`` for the
    root to follow in order. ``radius`` (m) is the distance at which a target counts as reached."""

    type: Literal["goal"]
    agent: int
    root: Point | None = None
    left_wrist: Point | None = None
    right_wrist: Point | None = None
    left_foot: Point | None = None
    right_foot: Point | None = None
    waypoints: Annotated[list[Point], Field(min_length=1, max_length=256)] | None = None
    radius: Annotated[Finite, Field(gt=0.0, le=10.0)] = 0.2

    @model_validator(mode="after")
    def _some_target(self):
        parts = [getattr(self, name) is not None for name in GOAL_PART_NAMES]
        if self.waypoints is not None and any(parts):
            raise ValueError("give either waypoints or part targets, not both")
        if self.waypoints is None and not any(parts):
            raise ValueError(f"give at least one of {', '.join(GOAL_PART_NAMES)} or waypoints")
        return self


class ClearGoal(_Message):
    """The listed agents stop steering toward their goals and idle in place."""

    type: Literal["clear_goal"]
    agents: Annotated[list[int], Field(min_length=1, max_length=1024)]


class Step(_Message):
    """``step`` mode only: advance the session's agents by ``steps`` 10 Hz steps; the reply is one
    ``frame`` per step."""

    type: Literal["step"]
    steps: Annotated[int, Field(ge=1, le=100)] = 1


class Ping(_Message):
    type: Literal["ping"]


ClientMessage = Annotated[Union[Hello, SetScene, AddAgents, RemoveAgents, Goal, ClearGoal, Step, Ping],
                          Field(discriminator="type")]
CLIENT_ADAPTER: TypeAdapter = TypeAdapter(ClientMessage)


# --- server -> client ------------------------------------------------------------------------


class Limits(BaseModel):
    """The server's limits, as the ``welcome`` frame reports them."""

    max_message_bytes: int
    max_mesh_bytes: int
    max_scene_voxels: int
    max_agents_per_session: int
    max_sessions: int
    max_agents: int
    send_queue_frames: int


class Welcome(_Message):
    type: Literal["welcome"] = "welcome"
    version: int = PROTOCOL_VERSION
    session: str
    mode: Literal["realtime", "step"]
    frames: Literal["json", "binary"] = "json"
    tick_hz: float
    presets: list[str]
    joint_names: list[str]
    joint_parents: list[int]
    limits: Limits


class SceneReady(_Message):
    """The scene the session now has: its grid (``origin`` m, ``unit`` m, ``shape``) and, for
    drawing, the solid cells of a coarsened copy (``view_unit`` m, ``view_origin``) as ``[i, j, k]``
    indices, at most ``Limits``-bounded many (``view_truncated`` when some were left out)."""

    type: Literal["scene_ready"] = "scene_ready"
    name: str
    origin: list[float]
    unit: float
    shape: list[int]
    dynamic: bool
    view_origin: list[float]
    view_unit: float
    view_cells: list[list[int]]
    view_truncated: bool


class AgentsAdded(_Message):
    type: Literal["agents_added"] = "agents_added"
    agents: list[int]


class AgentsRemoved(_Message):
    type: Literal["agents_removed"] = "agents_removed"
    agents: list[int]


class Ack(_Message):
    """Acknowledges a ``goal`` or ``clear_goal``."""

    type: Literal["ack"] = "ack"
    request: str


class AgentPose(BaseModel):
    id: int
    trans: list[float]
    joints: list[list[float]]
    poses: list[list[float]]
    reached: bool
    done: bool
    goal_distance: float
    penetration: int


class Frame(_Message):
    """One 10 Hz step of the session's agents: ``tick`` (server tick count, or the session's own
    step count in step mode), ``t`` (s, session time of the step)."""

    type: Literal["frame"] = "frame"
    tick: int
    t: float
    agents: list[AgentPose]


class Pong(_Message):
    type: Literal["pong"] = "pong"


class Error(_Message):
    """A frame the server could not act on: ``field`` names the part of it at fault (dotted path,
    empty for the whole frame), ``message`` says what is wrong."""

    type: Literal["error"] = "error"
    field: str
    message: str
    request: str | None = None


ServerMessage = Annotated[Union[Welcome, SceneReady, AgentsAdded, AgentsRemoved, Ack, Frame, Pong, Error],
                          Field(discriminator="type")]


class ProtocolError(Exception):
    """A client frame that cannot be acted on: ``field`` (dotted path) and ``message``."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field or '(message)'}: {message}")
        self.field, self.message = field, message


def parse_client(text: str | bytes) -> BaseModel:
    """One client frame as its message model, or :class:`ProtocolError` naming the first bad field."""
    try:
        return CLIENT_ADAPTER.validate_json(text)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        loc = [str(part) for part in first.get("loc", ())]
        # a discriminated union puts the message type first in the path: drop it from the field
        if loc and loc[0] in _TYPES:
            loc = loc[1:]
        field = ".".join(loc)
        message = first.get("msg", "invalid")
        if first.get("type") == "union_tag_invalid":
            field, message = "type", f"unknown message type; expected one of {', '.join(sorted(_TYPES))}"
        elif first.get("type") == "union_tag_not_found":
            field, message = "type", "missing 'type'"
        elif first.get("type") in ("json_invalid", "model_type", "model_attributes_type"):
            field = ""
        return _raise(field, message)


def _raise(field: str, message: str):
    raise ProtocolError(field, message)


_TYPES = {"hello", "scene", "add_agents", "remove_agents", "goal", "clear_goal", "step", "ping"}


def json_schema() -> dict:
    """JSON Schema of the protocol: ``client`` (frames a client sends) and ``server`` (replies)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"hoi-serve protocol, version {PROTOCOL_VERSION}",
        "version": PROTOCOL_VERSION,
        "client": CLIENT_ADAPTER.json_schema(),
        "server": TypeAdapter(ServerMessage).json_schema(),
    }


def schema_text() -> str:
    """:func:`json_schema` as the committed file holds it (sorted keys, 2-space indent)."""
    return json.dumps(json_schema(), indent=2, sort_keys=True) + "\n"


if __name__ == "__main__":
    print(schema_text(), end="")
