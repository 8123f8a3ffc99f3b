"""``hoi-train``: train the occupancy-conditioned controller on MOB stores."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hoi_controller.config import PRESETS, ConfigError, load_config
from mob_builder.errors import MobError

app = typer.Typer(add_completion=False, pretty_exceptions_show_locals=False)

#: Exit status of a usage error: bad arguments or config, or inputs that cannot start the run.
USAGE_ERROR = 2
#: Exit status of a training run that failed after it started (the last good checkpoint stays).
RUN_FAILED = 1

EXIT_CODES = """Exit status:
  0   trained to the last iteration (or --max-steps)
  1   training failed: a non-finite loss, or a shard met while training
      that cannot be read or holds non-finite values (the last good
      checkpoint is kept)
  2   usage error: bad arguments or config (unknown key, bad value, no
      such config file); a store that is missing, unreadable or has no
      windows; --resume without a usable checkpoint (none, refused,
      unreadable, or of another model config or loader setting);
      --device cuda without CUDA"""


@app.command(epilog=EXIT_CODES)
def train(
    shards: Annotated[list[str], typer.Option("--shards", help="MOB store(s) with windows (path or fsspec URL); repeat for several.")],
    config: Annotated[str, typer.Option(help="'paper', 'authors' (the authors' code's rules), 'tiny' or a YAML file (with optional 'preset:' and model/loss/train sections).")] = "paper",
    set_: Annotated[list[str], typer.Option("--set", help="Override a config key: --set train.lr=3e-4 (repeatable).")] = [],  # noqa: B006
    out: Annotated[Path | None, typer.Option(help="Run folder (checkpoints, TensorBoard); default runs/<config>.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue from the latest checkpoint in --out, exactly.")] = False,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    max_steps: Annotated[int | None, typer.Option(help="Stop after this iteration (the LR schedule keeps its full length).")] = None,
    compile: Annotated[bool, typer.Option(help="torch.compile the network (CUDA).")] = False,
    skip_bad_shards: Annotated[bool, typer.Option(help="Skip unreadable shards with a warning instead of failing.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar with ETA.")] = True,
    tensorboard: Annotated[bool, typer.Option(help="Write TensorBoard logs to OUT/tensorboard.")] = True,
) -> None:
    """Train with scheduled sampling over 4-step rollouts (paper section 3.4); multi-GPU with
    `torchrun --nproc_per_node N -m hoi_controller.cli ...`. Checkpoints every train.checkpoint_every
    iterations and at the end in OUT/checkpoints.

    --resume continues from the latest checkpoint with the config given here: the model
    section, batch size, rollout, goal sampling, seed, loader workers and optimiser must be
    the checkpoint's (a difference is an error naming the keys); any other change (--set
    train.lr=..., loss weights, iterations) applies and is printed."""
    from hoi_controller.train import RunOptions, TrainingInputError
    from hoi_controller.train import train as run

    try:
        preset, path = (config, None) if config in PRESETS else (None, config)
        cfg = load_config(path, set_, preset=preset)
        options = RunOptions(stores=shards, out=out or Path("runs") / Path(config).stem, resume=resume, device=device,
                             max_steps=max_steps, compile=compile, progress=progress, tensorboard=tensorboard,
                             skip_bad_shards=skip_bad_shards)
        summary = run(cfg, options, log=typer.echo)
    except (ConfigError, TrainingInputError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(USAGE_ERROR) from None
    except MobError as exc:  # TrainingError: the run started and failed
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(RUN_FAILED) from None
    if summary["rank"] != 0:
        return
    last = summary["history"][-1] if summary["history"] else {}
    typer.echo(f"trained to iteration {summary['steps']}: loss {last.get('total', float('nan')):.4f}; "
               f"checkpoint {summary['checkpoint']}")


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover - `python -m hoi_controller.cli` (torchrun)
    main()
