"""``hoi-zoo``: list, show, download, verify and register zoo models."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from mob_builder.errors import MobError

app = typer.Typer(add_completion=False, pretty_exceptions_show_locals=False, no_args_is_help=True,
                  help="The model zoo: trained controllers by name, with their sha256 and measured metrics.")

#: Exit status of a failed command (unknown name, hash mismatch, bad report, refused checkpoint).
FAILED = 1


def _fail(exc: MobError) -> None:
    typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
    raise typer.Exit(FAILED)


def _row(metrics: dict) -> str:
    from hoi_controller.metrics import TABLE_COLUMNS

    model = metrics.get("model", {})
    return " ".join(f"{label} {'-' if model.get(key) is None else format(model[key], '.2f')}"
                    for key, label in TABLE_COLUMNS)


@app.command("list")
def list_() -> None:
    """Every model in the registry: name, size, local or not, its measured row."""
    from hoi_controller import zoo

    try:
        models = zoo.read_registry()["models"]
        width = max([16, *map(len, models)])
        for name in sorted(models):
            item = models[name]
            here = "local" if zoo.local_path(name) else "remote"
            of = f"  ({item['ablation']} of {item['ablation_of']})" if item.get("ablation_of") else ""
            typer.echo(f"{name:<{width}} {item['bytes'] / 1e6:6.2f} MB  {here:<6}  {_row(item.get('metrics', {}))}{of}")
        if not models:
            typer.echo(f"(no models in {zoo.registry_path()})")
    except MobError as exc:
        _fail(exc)


@app.command()
def show(name: Annotated[str, typer.Argument(help="Zoo model name.")]) -> None:
    """The registry entry of NAME as JSON, with "ablations": {label: zoo name} of the entries
    registered as its ablations (hoi-eval --checkpoint NAME adds their rows)."""
    from hoi_controller import zoo

    try:
        item = dict(zoo.entry(name), ablations=dict(zoo.ablations_of(name)))
        typer.echo(json.dumps(item, indent=1, sort_keys=True))
    except MobError as exc:
        _fail(exc)


@app.command()
def download(name: Annotated[str, typer.Argument(help="Zoo model name.")],
             force: Annotated[bool, typer.Option(help="Fetch again even when a verified copy is local.")] = False,
             progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True) -> None:
    """Fetch NAME's weights into the cache ($HOI_ZOO_CACHE, ~/.cache/hoi-zoo); checked by sha256."""
    from hoi_controller import zoo

    try:
        typer.echo(str(zoo.download(name, force=force, progress=progress)))
    except MobError as exc:
        _fail(exc)


@app.command()
def verify(name: Annotated[str, typer.Argument(help="Zoo model name.")]) -> None:
    """Re-hash NAME's local weights against the registry and read them back."""
    from hoi_controller import zoo

    try:
        path = zoo.verify(name)
    except MobError as exc:
        _fail(exc)
    typer.echo(f"{name}: ok ({path}, sha256 {zoo.entry(name)['sha256']})")


@app.command()
def register(
    checkpoint: Annotated[Path, typer.Argument(help="Training checkpoint (.pt) or weights (.safetensors).")],
    eval_: Annotated[Path, typer.Option("--eval", help="hoi-eval report folder (metrics.json) of this checkpoint.")],
    name: Annotated[str, typer.Option(help="Zoo name to register it under.")],
    licence: Annotated[str, typer.Option(help="Licence of the weights.")] = "Apache-2.0",
    description: Annotated[str, typer.Option(help="One line on what it is.")] = "",
    url: Annotated[str | None, typer.Option(help="https:// or file:// URL others download the weights from.")] = None,
    ablation_of: Annotated[str | None, typer.Option(help="Register it as an ablation of this zoo model (with --ablation).")] = None,
    ablation: Annotated[str | None, typer.Option(help="Which ablation: 'w/o occupancy', 'w/o FR', 'w/o L_pen' or 'w/o L_field' (its config must switch that off).")] = None,
) -> None:
    """Write NAME's registry entry: safetensors weights, hashes, training stores and the
    metrics of the eval report (which must have evaluated exactly CHECKPOINT)."""
    from hoi_controller import zoo

    try:
        item = zoo.register(checkpoint, eval_, name, licence=licence, description=description, url=url,
                            ablation_of=ablation_of, ablation=ablation)
    except MobError as exc:
        _fail(exc)
    typer.echo(f"registered {name}: {item['file']} ({item['bytes'] / 1e6:.2f} MB, sha256 {item['sha256']}); "
               f"{_row(item['metrics'])}")


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
