"""``hoi-generate``: run a trained controller from a start toward goals in a scene and write the motion.

Example::

    hoi-generate --checkpoint run/checkpoints/step-0001000.pt --scene room.npz --start 0,0,90 \\
        --goal 1.5,2.0,0.9 --seconds 10 --out motion.npz --video motion.mp4 --plot path.png

Writes an AMASS-style npz per agent (``poses [T, 156]`` SMPL-H, ``trans``, ``betas``, ``gender``,
``mocap_framerate`` 30, z up; ``--format smplx-dict`` for smplx's argument names), and optionally
an mp4 (headless render, :mod:`hoi_controller.video`) and a top-down PNG (:mod:`hoi_controller.plot`).
Every bad input is one message naming it, exit 2, before any rollout work.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from mob_builder.conventions import BODY_JOINT_NAMES, GOAL_JOINTS
from mob_builder.errors import MobError

app = typer.Typer(add_completion=False, help=__doc__.split("\n\n")[0], no_args_is_help=True)

GOAL_NAMES = {BODY_JOINT_NAMES[j]: k for k, j in enumerate(GOAL_JOINTS)} | {"root": 0}


class GenerateInputError(MobError, ValueError):
    """An option of hoi-generate that cannot be used; the message names it."""


def numbers(text: str, what: str, counts: tuple[int, ...]) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        raise GenerateInputError(f"{what}: expected {' or '.join(map(str, counts))} finite comma-separated numbers, "
                                 f"got {text!r}")
    return values


def parse_start(text: str, agents: int):
    """``X,Y[,HEADING_DEG]`` standing on the floor; ``amass:PATH[@FRAME]``; ``mob:STORE::SEQUENCE[@FRAME]``."""
    from hoi_controller.starts import AgentStart, standing_start, start_from_amass, start_from_sequence

    def frame_of(rest: str) -> tuple[str, int]:
        if "@" in rest:
            head, _, frame = rest.rpartition("@")
            if frame.isdigit():
                return head, int(frame)
        return rest, 0

    if text.startswith("amass:"):
        path, frame = frame_of(text[len("amass:"):])
        start = start_from_amass(path, frame)
    elif text.startswith("mob:"):
        body, frame = frame_of(text[len("mob:"):])
        if "::" not in body:
            raise GenerateInputError(f"--start {text!r}: a store start is mob:STORE::SEQUENCE_ID[@FRAME]")
        store, _, sequence = body.partition("::")
        start = start_from_sequence(store, sequence, frame)
    else:
        values = numbers(text, "--start", (2, 3))
        heading = math.radians(values[2]) if len(values) == 3 else 0.0
        # several agents from one standing start stand side by side, 0.8 m apart, across the heading
        side = np.array([math.sin(heading), -math.cos(heading), 0.0])
        offsets = (np.arange(agents) - (agents - 1) / 2)[:, None] * 0.8 * side
        return standing_start(np.array([values[0], values[1], 0.0]) + offsets, heading)
    return AgentStart.cat([start] * agents)


def parse_goal(texts: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
    """``X,Y,Z`` (root) or ``JOINT=X,Y,Z`` (root, left_wrist, right_wrist, left_foot, right_foot)."""
    if not texts:
        return None
    targets, mask = np.zeros((5, 3)), np.zeros(5, bool)
    for text in texts:
        name, _, value = text.rpartition("=")
        name = name or "root"
        if name not in GOAL_NAMES:
            raise GenerateInputError(f"--goal {text!r}: unknown joint {name!r} (known: {', '.join(GOAL_NAMES)})")
        targets[GOAL_NAMES[name]] = numbers(value, f"--goal {text!r}", (3,))
        mask[GOAL_NAMES[name]] = True
    return targets, mask


def parse_waypoints(text: str | None) -> np.ndarray | None:
    """``X,Y;X,Y;...`` floor points (z = 0) or ``X,Y,Z;...``."""
    if not text:
        return None
    points = [numbers(p, "--waypoints", (2, 3)) for p in text.split(";") if p.strip()]
    return np.array([p + [0.0] if len(p) == 2 else p for p in points])


def load_any_scene(path: str):
    """A scene from ``--scene``: whatever :mod:`mob_builder.scene` reads (a saved ``.npz`` scene; with
    the scenes package's ``load_scene_source``, meshes, YAML scenes and presets too)."""
    import mob_builder.scene as scenes

    loader = getattr(scenes, "load_scene_source", None)
    if loader is not None:
        return loader(path)
    if not Path(path).is_file():
        raise GenerateInputError(f"--scene {path}: no such scene file")
    return scenes.load_scene(path)


def parse_size(text: str) -> tuple[int, int]:
    width, _, height = text.lower().partition("x")
    if not (width.isdigit() and height.isdigit()) or int(width) % 8 or int(height) % 8 or not (
            16 <= int(width) <= 4096 and 16 <= int(height) <= 4096):
        raise GenerateInputError(f"--video-size {text!r}: expected WIDTHxHEIGHT, multiples of 8 from 16 to 4096")
    return int(width), int(height)


def agent_path(out: Path, agent: int, agents: int) -> Path:
    return out if agents == 1 else out.with_name(f"{out.stem}_agent{agent}{out.suffix}")


@app.command()
def generate(
    checkpoint: Annotated[Path, typer.Option(help="Training checkpoint (hoi-train's checkpoints/step-*.pt).")],
    scene: Annotated[str, typer.Option(help="Scene: a saved scene .npz, a mesh, a point cloud, a YAML scene or a "
                                            "preset name (revolving-door, sliding-obstacle).")],
    out: Annotated[Path, typer.Option(help="Output motion .npz (one per agent: _agentK added when --agents > 1).")],
    start: Annotated[str, typer.Option(help="X,Y or X,Y,HEADING_DEG standing on the floor; amass:PATH or "
                                            "amass:PATH@FRAME; mob:STORE::SEQUENCE_ID or mob:STORE::SEQUENCE_ID@FRAME "
                                            "(FRAME at 30 FPS).")] = "0,0,0",
    goal: Annotated[Optional[list[str]], typer.Option(help="Goal joint target X,Y,Z (root) or JOINT=X,Y,Z "
                                                           "(root, left_wrist, right_wrist, left_foot, right_foot); "
                                                           "repeat for several joints.")] = None,
    waypoints: Annotated[Optional[str], typer.Option(help="Floor points X,Y;X,Y;... walked in order.")] = None,
    sit: Annotated[Optional[str], typer.Option(help="Sit on this SAMP object (a .yaml, or a name in --objects).")] = None,
    objects: Annotated[Optional[Path], typer.Option(help="Folder of SAMP object YAMLs for --sit.")] = None,
    sit_at: Annotated[str, typer.Option(help="Where the --sit object stands: X,Y or X,Y,YAW_DEG.")] = "0,0,0",
    seconds: Annotated[float, typer.Option(help="Seconds to generate.")] = 10.0,
    radius: Annotated[float, typer.Option(help="Goal radius (m): reached within it.")] = 0.2,
    agents: Annotated[int, typer.Option(help="Agents rolled out together (different noise).")] = 1,
    seed: Annotated[int, typer.Option(help="Noise seed.")] = 0,
    noise: Annotated[float, typer.Option(help="Noise scale (0 = the mean motion).")] = 1.0,
    field: Annotated[bool, typer.Option(help="Field regulation.")] = True,
    fmt: Annotated[str, typer.Option("--format", help="amass or smplx-dict.")] = "amass",
    video: Annotated[Optional[Path], typer.Option(help="Also write an mp4 of agent 0 (headless render).")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="Also write a top-down PNG of the paths.")] = None,
    video_size: Annotated[str, typer.Option(help="Video width x height in pixels (multiples of 8).")] = "480x360",
    device: Annotated[str, typer.Option(help="cpu, cuda or auto.")] = "auto",
    progress: Annotated[bool, typer.Option(help="Progress bars.")] = True,
) -> None:
    """Generate motion with a trained controller: npz per agent, optional mp4 and PNG.

    Exit codes: 0 success; 1 the video could not be made (no EGL/renderer; the motion is written); 2 bad input (an option, a start inside solid, a goal outside the
    scene, a NaN, an unknown object, a file that is not a checkpoint), named in one message.
    """
    options = dict(locals())
    from hoi_controller.video import VideoError

    try:
        summary = run_generate(**options)
    except VideoError as exc:  # the motion was written; the machine cannot render
        typer.echo(f"hoi-generate: {exc}", err=True)
        raise typer.Exit(1) from None
    except MobError as exc:
        typer.echo(f"hoi-generate: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(summary)


def run_generate(checkpoint, scene, out, start="0,0,0", goal=None, waypoints=None, sit=None, objects=None, sit_at="0,0,0",
                 seconds=10.0, radius=0.2, agents=1, seed=0, noise=1.0, field=True, fmt="amass", video=None, plot=None,
                 video_size="480x360", device="auto", progress=True) -> str:
    """What ``hoi-generate`` does, in-process; ``scene`` may also be a :class:`~mob_builder.scene.Scene`.
    Returns the summary text; raises a MobError for bad input."""
    import torch

    from hoi_controller.policy import load_policy
    from hoi_controller.rollout import RolloutEngine
    from hoi_controller.trajectory import write_motion

    if fmt not in ("amass", "smplx-dict"):
        raise GenerateInputError(f"--format {fmt!r}: expected amass or smplx-dict")
    if not (math.isfinite(seconds) and 0 < seconds <= 600):
        raise GenerateInputError(f"--seconds {seconds}: expected 0 < seconds <= 600")
    if not 1 <= agents <= 4096:
        raise GenerateInputError(f"--agents {agents}: expected 1 to 4096")
    if sum(x is not None and x != [] for x in (goal, waypoints, sit)) > 1:
        raise GenerateInputError("give one of --goal, --waypoints and --sit")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    goal_parts = parse_goal(goal or [])
    points = parse_waypoints(waypoints)
    place = numbers(sit_at, "--sit-at", (2, 3))
    size = parse_size(video_size)
    from mob_builder.scene import Scene

    world = scene if isinstance(scene, Scene) else load_any_scene(scene)
    policy = load_policy(checkpoint, device=device)
    starts = parse_start(start, agents)
    engine = RolloutEngine(policy, seed=seed, noise_scale=noise, field_regulation=field)
    ids = engine.add_agents(starts, world)
    if goal_parts is not None:
        engine.set_goal(ids, goal_parts[0], goal_parts[1], radius)
    elif points is not None:
        engine.set_waypoints(ids, points, radius)
    elif sit is not None:
        engine.set_sit(ids, sit, objects, position=(place[0], place[1], 0.0),
                       yaw=math.radians(place[2]) if len(place) == 3 else 0.0, radius=radius)
    now = engine.current()  # the goals as given, marked in the video
    marks = now.goal_world[0][now.goal_mask[0]].cpu().numpy() if (goal_parts is not None or sit) else np.zeros((0, 3))
    if points is not None:
        marks = points + [0.0, 0.0, engine.pelvis_height]
    tick = time.perf_counter()
    trajectory = engine.run(seconds, progress=progress)
    elapsed = time.perf_counter() - tick
    lines = []
    for a, agent in enumerate(ids.tolist()):
        motion = trajectory.to_motion(agent)
        path = write_motion(agent_path(out, a, agents), motion, fmt)
        reached = np.flatnonzero(trajectory.reached[a])
        when = f"reached at {trajectory.t[a, reached[0]]:.1f} s" if reached.size else "not reached"
        lines.append(f"agent {agent}: {when}, goal distance {trajectory.goal_distance[a, -1]:.3f} m, "
                     f"penetrated voxels per frame {trajectory.penetration[a].mean():.1f}, {motion.num_frames} frames "
                     f"-> {path}")
    if plot is not None:
        from hoi_controller.plot import plot_paths

        volume, grid = world.grid_at(0.0)
        plot_paths(plot, trajectory, np.asarray(volume, bool), grid, points)
        lines.append(f"plot -> {plot}")
    if video is not None:
        from hoi_controller.video import render_video

        render_video(video, trajectory.to_motion(int(ids[0])), world, marks if len(marks) else None, size=size,
                     progress=progress)
        lines.append(f"video -> {video}")
    rate = trajectory.ids.size * (trajectory.steps - 1) / max(elapsed, 1e-9)
    lines.append(f"{trajectory.ids.size} agent(s), {seconds:g} s in {elapsed:.1f} s ({rate:.0f} agent-steps/s) "
                 f"on {engine.device}")
    return "\n".join(lines)


def main() -> None:
    app(prog_name="hoi-generate")


if __name__ == "__main__":
    sys.exit(main())
