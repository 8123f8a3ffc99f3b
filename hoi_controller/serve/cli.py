"""``hoi-serve`` (the controller over WebSocket, with the live viewer) and ``hoi-view`` (the same
viewer playing a generated motion file back)."""

from __future__ import annotations

import os
from typing import Annotated

import typer

from mob_builder.errors import MobError

#: Exit status of a usage error: bad arguments, a checkpoint or scene that cannot be loaded.
USAGE_ERROR = 2

serve_app = typer.Typer(add_completion=False, pretty_exceptions_show_locals=False)
view_app = typer.Typer(add_completion=False, pretty_exceptions_show_locals=False)


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(USAGE_ERROR)


def build_server(checkpoint: str, device: str = "cpu", store: str | None = None, token: str | None = None,
                 limits=None, seed: int = 0, precision: str = "float32"):
    """The FastAPI app serving ``checkpoint`` (path or zoo name) on ``device`` at ``precision``."""
    from hoi_controller.policy import load_policy
    from hoi_controller.serve.app import create_app
    from hoi_controller.serve.scenes import SceneCatalog
    from hoi_controller.serve.sessions import ServeLimits, SessionManager
    from hoi_controller.serve.ticker import Backend, Ticker

    limits = limits or ServeLimits()
    policy = load_policy(checkpoint, device=device, precision=precision)
    ticker = Ticker(Backend.from_policy(policy, device=device, seed=seed), on_step=lambda *_: None)
    catalog = SceneCatalog(store, max_mesh_bytes=limits.max_mesh_bytes, max_scene_voxels=limits.max_scene_voxels)
    return create_app(SessionManager(ticker, catalog, limits), token=token)


@serve_app.command()
def serve(
    checkpoint: Annotated[str, typer.Option(help="Training checkpoint (.pt) or zoo name of the controller.")],
    host: Annotated[str, typer.Option(help="Address to bind; beyond loopback a --token is required.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.")] = 8765,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    precision: Annotated[str, typer.Option(help="float32, or int8 (CPU only): the occupancy embedding and "
                                                "feed-forward layers in int8, 1.3-1.6x less network time, output "
                                                "within 2 % of float32's (README \"hoi-serve\").")] = "float32",
    max_agents: Annotated[int, typer.Option(help="Most agents over all sessions.")] = 4096,
    max_sessions: Annotated[int, typer.Option(help="Most concurrent sessions.")] = 64,
    agents_per_session: Annotated[int, typer.Option(help="Most agents one session may place.")] = 64,
    store: Annotated[str | None, typer.Option(help="MOB store whose sequence ids sessions may use as scenes.")] = None,
    token: Annotated[str | None, typer.Option(help="Clients must give this token (?token= or Bearer); "
                                                   "default $MOB_SERVE_TOKEN.")] = None,
    compress: Annotated[bool, typer.Option(help="Offer WebSocket permessage-deflate (for slow links: it costs "
                                                "the server CPU on every frame of every client).")] = False,
) -> None:
    """Serve the controller: open http://HOST:PORT/ for the viewer; clients speak the JSON protocol
    on ws://HOST:PORT/ws (README "hoi-serve"). Stop with Ctrl-C."""
    import uvicorn

    from hoi_controller.serve.app import check_bind, listening_socket, uvicorn_config
    from hoi_controller.serve.sessions import ServeLimits

    token = token or os.environ.get("MOB_SERVE_TOKEN") or None
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            _fail("--device cuda but CUDA is not available")
    limits = ServeLimits(max_agents=max_agents, max_sessions=max_sessions, max_agents_per_session=agents_per_session)
    try:
        check_bind(host, token)
        app = build_server(checkpoint, device=device, store=store, token=token, limits=limits, precision=precision)
    except MobError as exc:
        _fail(str(exc))
    try:
        sock = listening_socket(host, port, limits.send_buffer_bytes)
    except OSError as exc:
        _fail(f"cannot listen on {host}:{port}: {exc.strerror or exc}")
    typer.echo(f"hoi-serve: {checkpoint} on {device}" + (f" ({precision})" if precision != "float32" else "")
               + f"; viewer at http://{host}:{port}/")
    uvicorn.Server(uvicorn_config(app, limits, ws_per_message_deflate=compress)).run(sockets=[sock])


@view_app.command()
def view(
    motion: Annotated[str, typer.Argument(help="Motion file written by hoi-generate (AMASS-style .npz).")],
    scene: Annotated[str | None, typer.Option(help="Scene: a preset name or a saved scene .npz.")] = None,
    host: Annotated[str, typer.Option(help="Address to bind (loopback only).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.")] = 8766,
) -> None:
    """Open the hoi-serve viewer on a motion file: http://HOST:PORT/ plays it back over its scene."""
    import uvicorn

    from hoi_controller.serve.app import create_app, is_loopback
    from hoi_controller.serve.playback import load_playback

    if not is_loopback(host):
        _fail(f"--host {host}: hoi-view binds loopback addresses only")
    try:
        data = load_playback(motion, scene)
    except MobError as exc:
        _fail(str(exc))
    typer.echo(f"hoi-view: {motion} ({len(data['joints'])} frames) at http://{host}:{port}/")
    uvicorn.run(create_app(None, playback=data), host=host, port=port, log_level="warning")


def serve_main() -> None:
    serve_app()


def view_main() -> None:
    view_app()


if __name__ == "__main__":
    serve_main()
