"""``hoi-eval``: the paper's goal-reaching metrics (Table 1) of a checkpoint or zoo model on MOB test clips."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mob_builder.errors import MobError

app = typer.Typer(add_completion=False, pretty_exceptions_show_locals=False)

EXIT_CODES = """Exit status:
  0   evaluated; OUT/metrics.json, OUT/table.md (and plots) written
  1   evaluation failed (a store that cannot be read, no test clips)
  2   usage error (a --baseline without LABEL=, a label given twice),
      or a checkpoint (model or baseline) that is refused (missing, not a
      checkpoint or weights file, pickled code, wrong feature layout,
      a zoo model whose sha256 does not match)"""


@app.command(epilog=EXIT_CODES)
def evaluate(
    shards: Annotated[list[str], typer.Option("--shards", help="MOB store(s) to take clips from; repeat for several.")],
    checkpoint: Annotated[str | None, typer.Option(help="Training checkpoint (.pt), weights (.safetensors) or zoo name (hoi-zoo list).")] = None,
    split: Annotated[str, typer.Option(help="Split whose sequences give the clips.")] = "test",
    clips: Annotated[int | None, typer.Option(help="At most this many 3 s clips (in store and sequence order).")] = None,
    out: Annotated[Path, typer.Option(help="Report folder (metrics.json, table.md, plots, finished batches).")] = Path("report"),
    seconds: Annotated[float, typer.Option(help="Seconds generated per clip (paper: 10).")] = 10.0,
    batch_size: Annotated[int, typer.Option(help="Clips rolled out at once.")] = 32,
    seed: Annotated[int, typer.Option(help="Seed of the controller's noise (batch b uses its own stream).")] = 0,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    precision: Annotated[str, typer.Option(help="float32, or int8: the checkpoints' heavy linear layers in int8 for CPU "
                                                "inference (hoi_controller.quantize), to measure what that costs.")] = "float32",
    methods: Annotated[str, typer.Option(help="Comma-separated rows: gt, model, straight-line.")] = "gt,model,straight-line",
    baseline: Annotated[list[str] | None, typer.Option("--baseline", help="LABEL=CKPT or LABEL=ZOO_NAME: another checkpoint rolled out like the model (same clips and seeds), a row named LABEL (e.g. 'w/o FR=runs/nofr/checkpoints/step-0001000.pt'); repeat for several.")] = None,
    ablations: Annotated[bool, typer.Option(help="With a zoo name as --checkpoint, add a row for each ablation the zoo registers for it (hoi-zoo show NAME lists them).")] = True,
    plots: Annotated[bool, typer.Option(help="Write success/corpus/path plots (needs matplotlib).")] = True,
    dynamic: Annotated[str | None, typer.Option(help="Also walk agents through a dynamic scene (preset or file, e.g. revolving-door): OUT/dynamic.json.")] = None,
    dynamic_agents: Annotated[int, typer.Option(help="Agents in the dynamic-scene run.")] = 4,
    dynamic_seconds: Annotated[float, typer.Option(help="Seconds of the dynamic-scene run.")] = 20.0,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Each clip: start pose from its first frame, goal (root, wrists, feet) from its last,
    SECONDS of generation in the clip's own scene; Suc, DT, Time, FS, PEN, ERP per clip and per
    method in the paper's layout (GT, baselines, w/o occupancy, the model, its ablations).
    Resumable: finished batches of each row in OUT/batches are kept."""
    import torch

    from hoi_controller.evaluate import METHODS, EvalError, EvalUsageError, markdown_table, parse_baseline
    from hoi_controller.evaluate import evaluate as run
    from hoi_controller.policy import PolicyError

    chosen = tuple(m.strip() for m in methods.split(",") if m.strip())
    unknown = [m for m in chosen if m not in METHODS]
    if unknown or not chosen:
        typer.secho(f"error: --methods {methods!r}: choose from {', '.join(METHODS)}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    if dynamic and not checkpoint:
        typer.secho("error: --dynamic needs --checkpoint", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    from hoi_controller.quantize import PRECISIONS

    if precision not in PRECISIONS:
        typer.secho(f"error: --precision {precision!r}: choose from {', '.join(PRECISIONS)}", fg=typer.colors.RED,
                    err=True)
        raise typer.Exit(2)
    if batch_size < 1 or seconds <= 0:
        typer.secho("error: --batch-size and --seconds must be positive", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    try:
        others = [parse_baseline(text) for text in baseline or []]
    except EvalUsageError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    if device == "auto":  # int8 runs on the CPU
        device = "cuda" if torch.cuda.is_available() and precision == "float32" else "cpu"
    try:
        report = run(checkpoint, shards, out, split=split, clips=clips, batch_size=batch_size, seconds=seconds,
                     seed=seed, device=device, methods=chosen, progress=progress, plots=plots, log=typer.echo,
                     baselines=others, ablations=ablations, precision=precision)
    except (PolicyError, EvalError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        usage = isinstance(exc, (PolicyError, EvalUsageError)) or "--checkpoint" in str(exc)
        raise typer.Exit(2 if usage else 1) from None
    except MobError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    name = Path(checkpoint).stem if checkpoint else ""
    typer.echo(markdown_table(report, name))
    if dynamic:
        import json

        from hoi_controller.evaluate import dynamic_eval
        from hoi_controller.policy import load_policy

        try:
            result = dynamic_eval(load_policy(checkpoint, device=device, precision=precision), dynamic, dynamic_agents, dynamic_seconds,
                                  seed=seed, device=device, progress=progress)
        except MobError as exc:
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1) from None
        (out / "dynamic.json").write_text(json.dumps(result, indent=1))
        passing = "-" if result["time_to_pass"] is None else f"{result['time_to_pass']:.1f} s"
        typer.echo(f"{dynamic}: pass-through {result['pass_rate']:.0f} % of {result['agents']} agents, "
                   f"{result['collisions_per_s']:.2f} collisions/s, time to pass {passing}")
    typer.echo(f"report: {out / 'metrics.json'}")


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
