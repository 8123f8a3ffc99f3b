"""Training the controller: ``hoi-train --shards mob.zarr --config tiny``.

One readable loop (nanoGPT-style): config -> data -> model -> optimiser -> loop -> checkpoint.

Each iteration takes a batch of runs of ``K + 1`` steps (``K = train.rollout_steps``, 4) and
rolls the model out over ``K`` steps with **scheduled sampling**: step 0 starts from the ground
truth; each sample is drawn once per iteration (``train.sampling_draw="rollout"``, the authors'
rule; ``"step"`` redraws before every step) to continue from its own predictions with
probability ``p`` (rising linearly from 0 to 0.8 over 30 epochs of 500 iterations, paper) or
from the ground truth. A sample that continues from its prediction gets its next state and
history from :func:`mob_builder.canonical.features.advance` (heading integrated from the
predicted root angular velocity, foot contacts recomputed from the predicted foot heights with
the windows' rule), its canonical occupancy re-sampled at the predicted pose from its scene
volume (:func:`canonical_occupancy` with ``model.occupancy_rule``, the call inference makes), its
goal re-expressed in the predicted frame, and its target's next state re-expressed in the
predicted frame (so the loss pulls the rollout back to the ground-truth motion in the world).
Predictions fed back are detached. By default (``train.update_every_rollout_step``, the authors'
rule) each of the ``K`` steps is followed by its own ``zero_grad / backward / step``
(:func:`train_iteration`); otherwise one update follows on the loss averaged over the steps.

Optimiser Adam (lr 1e-4), cosine annealing with warm restarts (T0 = 10 epochs, Tmult = 2,
eta_min 1e-6, stepped once per iteration), gradient clipping; bf16 autocast and optional ``torch.compile`` on CUDA;
multi-GPU and multi-node through ``torchrun`` (DDP; the loader splits shards by rank).
Checkpoints hold model, optimiser, scheduler, loader position, every RNG state, the resolved
config, the feature-layout version, the normalisation statistics, the code version and the
windows' foot-contact rule (``contact_rule``: ``"hard"``, ``"soft"`` or ``"hard+soft"``), so
``--resume`` continues exactly. A resumed run takes the config it is given (``--set`` included)
and logs what differs from the checkpoint's; only the model section and the keys the loader's
position and the optimiser's state depend on must match (:func:`resume_config`). Checkpoints
hold only tensors, plain containers, strings and numbers, and are read with
``torch.load(weights_only=True)``: a file that needs anything else to load (a pickled callable,
i.e. code) is refused naming the file and what it references. A shard with
non-finite inputs stops training naming the shard and the array (``--skip-bad-shards`` skips it);
a non-finite loss on finite inputs stops it naming the iteration and every shard of the batch.
The last good checkpoint is kept either way.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import pickle
import random
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hoi_controller.config import Config
from hoi_controller.data import WindowDataset, WindowLoader, load_stats
from hoi_controller.losses import controller_loss
from hoi_controller.model import Controller
from mob_builder import __version__
from mob_builder.canonical.features import (
    FEATURE_LAYOUT_VERSION,
    TARGET_LAYOUT,
    advance,
    check_layout_version,
    frame_heading,
    frame_root,
    goal_targets,
    reframe_state,
    state_joints,
)
from mob_builder.canonical.occupancy import canonical_occupancy, height_dropout, unpack_occupancy
from mob_builder.errors import MobError, StoreError

CHECKPOINT_VERSION = 2  # 2: numpy's RNG state as a tensor and plain values (1 held a numpy array)
READABLE_CHECKPOINTS = (CHECKPOINT_VERSION,)
KEEP_CHECKPOINTS = 3
CHECKPOINT_KEYS = ("checkpoint_version", "step", "model", "optimizer", "scheduler", "loader", "rng", "config",
                   "feature_layout_version", "stats")


class TrainingError(MobError):
    """Training cannot start or cannot go on (bad store, incompatible checkpoint, NaN loss).

    Raised as such, it is a failure of the run (``hoi-train`` exits 1); its subclass
    :class:`TrainingInputError` is a problem of what the run was given (exit 2).
    """


class TrainingInputError(TrainingError):
    """What the run was given cannot start it, found before the first iteration: a store that is
    missing, unreadable or without windows, a checkpoint to resume that is missing, refused or
    does not fit the config, an unavailable device."""


#: Config keys a resumed run must share with its checkpoint besides the whole ``model`` section:
#: the loader's saved position means something only for the same batches (size, rollout, goals,
#: seed, loader workers), and the optimiser's state only for the same algorithm.
RESUME_FIXED_KEYS = ("train.batch_size", "train.rollout_steps", "train.goal_horizon", "train.goal_keep_prob",
                     "train.goal_drop_all_prob", "train.seed", "train.num_workers", "train.optimizer")
#: Config keys of the learning-rate schedule and the optimiser's settings: a resumed run that
#: changes one continues on the new schedule at its own iteration.
SCHEDULE_KEYS = ("train.lr", "train.lr_min", "train.restart_epochs", "train.restart_mult",
                 "train.iterations_per_epoch", "train.weight_decay")


@dataclass
class RunOptions:
    """Where and how to run (not part of the model's config)."""

    stores: list[str]
    out: Path
    resume: bool = False
    device: str = "auto"  # auto | cpu | cuda
    max_steps: int | None = None  # stop after this iteration (the schedule still spans train.iterations)
    compile: bool = False
    progress: bool = True
    tensorboard: bool = True
    skip_bad_shards: bool = False


def code_version() -> str:
    """Package version plus the git commit of the checkout, when there is one."""
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{__version__}+{sha}" if sha else __version__


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainingInputError("--device cuda, but torch sees no CUDA device")
    return torch.device(name)


# --- distributed ----------------------------------------------------------------------------

def init_distributed(device: torch.device) -> tuple[int, int, torch.device]:
    """(rank, world size, device) under ``torchrun`` (WORLD_SIZE > 1), else (0, 1, device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device
    backend = "nccl" if device.type == "cuda" else "gloo"
    torch.distributed.init_process_group(backend)
    rank = torch.distributed.get_rank()
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    return rank, world, device


# --- one iteration --------------------------------------------------------------------------

def to_device(batch: dict, device: torch.device) -> dict:
    out = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor):
            out[key] = value.to(device, non_blocking=True)
        elif hasattr(value, "to") and key == "volumes":
            out[key] = value.to(device)
        else:
            out[key] = value
    return out


@dataclass
class RolloutState:
    """Where one batch's ``K``-step rollout stands: the inputs of its next step and who is self-fed.

    ``x [B, 269]``, ``h [B, 37]``, ``frame [B, 4]``, ``occupancy [B, 15625]`` bool: the inputs of
    step ``step`` (0 .. K - 1); ``own [B]`` bool: rows whose inputs came from their own
    predictions; ``chosen [B]`` bool: rows drawn to be self-fed for the whole rollout
    (``train.sampling_draw="rollout"``); ``occupancy_mask [B]``: occupancy given (fixed for the
    rollout); ``fed_back``: ``own`` of each step run so far (step 0: all False).
    """

    batch: dict
    config: Config
    sampling: float
    generator: torch.Generator
    x: torch.Tensor
    h: torch.Tensor
    frame: torch.Tensor
    occupancy: torch.Tensor
    own: torch.Tensor
    chosen: torch.Tensor
    occupancy_mask: torch.Tensor
    step: int = 0
    fed_back: list = dataclasses.field(default_factory=list)

    @property
    def steps(self) -> int:
        """K, the rollout's length."""
        return self.batch["x"].shape[1] - 1

    @property
    def done(self) -> bool:
        return self.step >= self.steps

    def draw(self) -> torch.Tensor:
        """``[B]`` uniform draws from the run's generator, on the batch's device."""
        b, device = self.x.shape[0], self.x.device
        return torch.rand(b, generator=self.generator, device=self.generator.device).to(device)


def occupancy_input(batch: dict, k: int, frame: torch.Tensor, own: torch.Tensor, config: Config) -> torch.Tensor:
    """``[B, 15625]`` bool canonical occupancy of step ``k`` seen from ``frame [B, 4]``, where rows
    ``own [B]`` stand at their predicted frames and the others at the ground truth's.

    Under the ``intersect`` rule the ground-truth rows take the stored windows' grids (made with
    that rule) and only the rows ``own`` are sampled from the scene; under another
    ``model.occupancy_rule`` every row is sampled with it (the same call inference makes)."""
    rule = config.model.occupancy_rule
    volumes, volume_index = batch["volumes"], batch["volume_index"]
    if rule != "intersect":
        return canonical_occupancy(volumes, volume_index, frame_root(frame), frame_heading(frame), rule=rule)
    occupancy = unpack_occupancy(batch["occupancy"][:, k])
    if own.any():
        rows = own.nonzero(as_tuple=True)[0]
        occupancy[rows] = canonical_occupancy(volumes, volume_index[rows], frame_root(frame[rows]),
                                              frame_heading(frame[rows]), rule=rule)
    return occupancy


def start_rollout(batch: dict, config: Config, sampling: float, generator: torch.Generator) -> RolloutState:
    """The rollout of ``batch`` before its first step; ``sampling`` is the scheduled-sampling
    probability of this iteration. Draws (in order): occupancy masks, then the self-fed rows."""
    x_all = batch["x"]
    b, device = x_all.shape[0], x_all.device
    state = RolloutState(batch, config, sampling, generator, x_all[:, 0], batch["h"][:, 0], batch["frame"][:, 0],
                         torch.zeros(0, dtype=torch.bool), torch.zeros(b, dtype=torch.bool, device=device),
                         torch.zeros(b, dtype=torch.bool, device=device), torch.ones(b, dtype=torch.bool, device=device))
    state.occupancy = occupancy_input(batch, 0, state.frame, state.own, config)
    state.occupancy_mask = state.draw() >= config.train.occupancy_mask_prob  # True = given, fixed for the run
    if config.train.sampling_draw == "rollout":
        state.chosen = state.draw() < sampling
    return state


class Rollout(torch.nn.Module):
    """The controller rolled out over one batch; ``forward(state, steps)`` runs the next ``steps``
    steps of a :class:`RolloutState` and returns their loss terms averaged over them.

    A module of its own so that DistributedDataParallel wraps what lies between two backward
    passes (gradients are synchronised once per update, whatever the controller is called inside):
    the whole rollout (``steps = K``, one update per batch) or one step of it (``steps = 1``,
    ``train.update_every_rollout_step``).
    """

    def __init__(self, controller: Controller, config: Config) -> None:
        super().__init__()
        self.controller = controller
        self.config = config

    def forward(self, state: RolloutState, steps: int) -> dict[str, torch.Tensor]:
        totals: dict[str, torch.Tensor] = {}
        for _ in range(steps):
            for key, value in rollout_step(self.controller, state).items():
                totals[key] = totals.get(key, 0.0) + value / steps
        return totals


def rollout_step(core: Controller, state: RolloutState) -> dict[str, torch.Tensor]:
    """Loss terms of the state's next step; the state then holds the inputs of the step after it.

    After the prediction, every row is advanced with :func:`advance` (heading integrated from
    the predicted angular velocity, foot contacts recomputed from the predicted heights with the
    windows' rule); the self-fed rows (``state.chosen``, or a fresh draw per step with
    ``train.sampling_draw="step"``) continue from it, with their canonical occupancy re-sampled
    at the predicted pose, the others from the ground truth. Predictions fed back are detached.
    """
    batch, config, k = state.batch, state.config, state.step
    if state.done:
        raise ValueError(f"the rollout has run all its {state.steps} steps")
    norm = core.normalizer
    frames, volumes, volume_index = batch["frame"], batch["volumes"], batch["volume_index"]
    x, h, frame, own = state.x, state.h, state.frame, state.own
    b = x.shape[0]
    goal = goal_targets(batch["goal_world"], frame)  # [B, 15] canonical of this step
    target = batch["y"][:, k]
    if own.any():  # targets of rolled-out rows: the ground-truth next state seen from their frame
        nxt = TARGET_LAYOUT["next_state"]
        moved = target.clone()
        moved[:, nxt] = reframe_state(target[:, nxt], frames[:, k], frame)
        target = torch.where(own[:, None], moved, target)
    occupancy = state.occupancy
    if config.train.occupancy_height_dropout:
        occupancy = height_dropout(occupancy, state_joints(x), state.draw())
    generator = state.generator
    noise = torch.randn((b, core.config.noise_dim), generator=generator, device=generator.device).to(x.device)
    prediction = core.predict(norm.normalise("x", x), norm.normalise("h", h), goal, batch["goal_mask"],
                               occupancy, state.occupancy_mask, noise=noise, frame=frame, volumes=volumes,
                               volume_index=volume_index)
    terms = controller_loss(prediction.y, norm.normalise("y", target), frame, volumes, volume_index,
                            state.occupancy_mask, norm, config.loss, prediction.field)
    state.fed_back.append(own)
    state.step = k + 1
    if state.done:
        return terms
    with torch.no_grad():
        step = advance(x, norm.denormalise("y", prediction.y.detach()), frame, foot_rest=batch["foot_rest"],
                       soft_contacts=batch["soft_contacts"])
        use = state.chosen if config.train.sampling_draw == "rollout" else state.draw() < state.sampling
        state.x = torch.where(use[:, None], step["x"], batch["x"][:, k + 1])
        state.h = torch.where(use[:, None], step["h"], batch["h"][:, k + 1])
        state.frame = torch.where(use[:, None], step["frame"], frames[:, k + 1])  # origin = the predicted root
        state.occupancy, state.own = occupancy_input(batch, k + 1, state.frame, use, config), use
    return terms


def rollout_losses(core: Controller, batch: dict, config: Config, sampling: float,
                   generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Losses of one batch's whole rollout, averaged over its ``K`` steps (no update in between)."""
    state = start_rollout(batch, config, sampling, generator)
    return Rollout(core, config)(state, state.steps)


def train_iteration(runner: torch.nn.Module, model: Controller, optimizer: torch.optim.Optimizer, batch: dict,
                    config: Config, sampling: float, generator: torch.Generator,
                    autocast=contextlib.nullcontext(), check=None) -> dict[str, float]:
    """One iteration on ``batch``: its ``K``-step rollout and the optimiser updates.

    ``train.update_every_rollout_step`` (the authors' rule): ``zero_grad / backward / step`` after
    each step, ``K`` updates, a step running on the weights the previous update left; otherwise
    one update on the loss averaged over the ``K`` steps. ``runner`` is the :class:`Rollout`
    (DDP-wrapped or not) of ``model``; ``check(terms)`` may raise before an update (non-finite
    loss). Returns every loss term averaged over the ``K`` steps, ``grad_norm`` (before clipping,
    mean over the updates) and ``updates``.
    """
    t = config.train
    state = start_rollout(batch, config, sampling, generator)
    chunks = [1] * state.steps if t.update_every_rollout_step else [state.steps]
    totals: dict[str, torch.Tensor] = {}
    norms = []
    for size in chunks:
        with autocast:
            terms = runner(state, size)
        if check is not None:
            check(terms)
        optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        norms.append(torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip if t.grad_clip > 0 else math.inf))
        optimizer.step()
        for key, value in terms.items():
            totals[key] = totals.get(key, 0.0) + value.detach() * (size / state.steps)
    record = {key: float(value) for key, value in totals.items()}
    record.update(grad_norm=float(torch.stack(norms).mean()), updates=len(chunks))
    return record


# --- checkpoints ------------------------------------------------------------------------------

#: globals of a format-1 checkpoint's numpy RNG state (a uint32 array). They are NOT allowed: given
#: to torch's ``weights_only`` loader, numpy's reconstructors take their shape and object lists from
#: the file unchecked (a short object list reads out of bounds), so such a file is refused instead.
LEGACY_NUMPY_GLOBALS = {"numpy._core.multiarray._reconstruct", "numpy.core.multiarray._reconstruct",
                        "numpy.ndarray", "numpy.dtype", "numpy.dtypes.UInt32DType"}


def rng_state(generator: torch.Generator) -> dict:
    """Every RNG state as tensors and plain values (what ``torch.load(weights_only=True)`` reads):
    numpy's legacy state tuple as its parts (the MT19937 key, 624 uint32 values, as an int64 tensor)."""
    kind, key, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"bit_generator": str(kind), "key": torch.from_numpy(key.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
             "python": [int(version), [int(v) for v in internal], gauss_next], "generator": generator.get_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict, generator: torch.Generator) -> None:
    """Restore :func:`rng_state`'s states."""
    torch.set_rng_state(state["torch"])
    saved = state["numpy"]
    np.random.set_state((saved["bit_generator"], saved["key"].numpy().astype(np.uint32), saved["pos"],
                         saved["has_gauss"], saved["cached_gaussian"]))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))
    generator.set_state(state["generator"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Path, payload: dict) -> None:
    """Atomic save (temporary file, then rename) so a crash never leaves a torn checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    old = sorted(path.parent.glob("step-*.pt"))[:-KEEP_CHECKPOINTS]
    for stale in old:
        stale.unlink(missing_ok=True)


def latest_checkpoint(out: Path) -> Path | None:
    found = sorted((out / "checkpoints").glob("step-*.pt"))
    return found[-1] if found else None


def _foreign_globals(path: Path) -> list[str]:
    """Globals the file's pickle references beyond what a safe load allows (read from its opcodes, not run)."""
    try:
        found = torch.serialization.get_unsafe_globals_in_checkpoint(path)
    except Exception:
        return []
    return sorted(set(found))


def load_checkpoint(path: Path) -> dict:
    """The checkpoint at ``path``, loaded with ``weights_only=True`` and no extra allowed globals:
    tensors, plain containers, strings and numbers only (never code, never a numpy object).

    Anything else (a file that is not a checkpoint, truncated, referencing other globals, of
    another format or feature layout) raises one-line :class:`TrainingInputError` naming the file.
    """
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        foreign = _foreign_globals(path)
        if foreign and set(foreign) <= LEGACY_NUMPY_GLOBALS:
            raise TrainingInputError(f"{path}: not a readable checkpoint: it holds numpy arrays, which hoi-train "
                                     "does not unpickle from files on disk (a format-1 checkpoint, written before "
                                     f"format {CHECKPOINT_VERSION}, holds its numpy RNG state so and cannot be "
                                     "resumed by this version)") from None
        if foreign:  # torch's own message suggests weights_only=False, which is exactly what we refuse
            raise TrainingInputError(f"{path}: refused: it references {', '.join(foreign)}, which no hoi-train "
                                     "checkpoint holds (loading it could run code); delete it to resume from the "
                                     "checkpoint before") from None
        raise TrainingInputError(f"{path}: not a readable checkpoint (its pickle is malformed or holds objects other "
                                 "than tensors, plain containers, strings and numbers)") from None
    except Exception as exc:  # truncated, not a torch file, unreadable
        first = (str(exc).strip().splitlines() or [""])[0]
        raise TrainingInputError(f"{path}: not a readable checkpoint (truncated or not a torch file: "
                                 f"{type(exc).__name__}: {first})") from None
    if not isinstance(payload, dict):
        raise TrainingInputError(f"{path}: not a hoi-train checkpoint (it holds a {type(payload).__name__})")
    if payload.get("checkpoint_version") not in READABLE_CHECKPOINTS:
        raise TrainingInputError(f"{path}: checkpoint format {payload.get('checkpoint_version')}, this code reads "
                                 f"{', '.join(map(str, READABLE_CHECKPOINTS))}")
    missing = [key for key in CHECKPOINT_KEYS if key not in payload]
    if missing:
        raise TrainingInputError(f"{path}: not a complete hoi-train checkpoint (missing {', '.join(missing)})")
    check_layout_version(payload.get("feature_layout_version"), f"{path}: a checkpoint", TrainingInputError,
                         "; it cannot continue on this code's stores")
    return payload


# --- the loop ---------------------------------------------------------------------------------

def make_scheduler(optimizer: torch.optim.Optimizer, config: Config):
    t = config.train
    return torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(optimizer, T_0=t.restart_iterations,
                                                                T_mult=t.restart_mult, eta_min=t.lr_min)


def schedule_at(optimizer: torch.optim.Optimizer, config: Config, step: int):
    """A scheduler for ``config`` at iteration ``step``, as if the run had used ``config`` from its
    start; the optimiser's learning rate and weight decay are set to match (its moments stay)."""
    for group in optimizer.param_groups:
        group["lr"] = group["initial_lr"] = config.train.lr
        group["weight_decay"] = config.train.weight_decay
    scheduler = make_scheduler(optimizer, config)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "step() before optimizer.step()": a replay, not training
        for _ in range(step):  # the same float steps as an uninterrupted run
            scheduler.step()
    return scheduler


def _flat(config: Config) -> dict[str, object]:
    return {f"{section}.{key}": value for section, values in config.to_dict().items() for key, value in values.items()}


def resume_config(saved: Config, given: Config, path: Path) -> tuple[Config, dict[str, tuple[object, object]]]:
    """The config a resumed run uses, and what changed against the checkpoint's (``{key: (old, new)}``).

    ``given`` wins, except that the ``model`` section and :data:`RESUME_FIXED_KEYS` must equal the
    checkpoint's: otherwise :class:`TrainingInputError` names each differing key with both values.
    """
    old, new = _flat(saved), _flat(given)
    differ = [key for key in new if old.get(key) != new[key]]
    fixed = [key for key in differ if key.startswith("model.") or key in RESUME_FIXED_KEYS]
    if fixed:
        listed = ", ".join(f"{key} (checkpoint {old.get(key)!r}, given {new[key]!r})" for key in fixed)
        again = " ".join(f"--set {key}={old.get(key)}" for key in fixed)
        raise TrainingInputError(f"{path}: cannot resume with a different {listed}: the model and the loader's "
                                 f"position depend on them; resume with the checkpoint's values ({again})")
    return given, {key: (old.get(key), new[key]) for key in differ}


def make_optimizer(model: torch.nn.Module, config: Config) -> torch.optim.Optimizer:
    t = config.train
    kind = torch.optim.AdamW if t.optimizer == "adamw" else torch.optim.Adam
    return kind(model.parameters(), lr=t.lr, weight_decay=t.weight_decay)


def batches(loader: WindowLoader) -> Iterator[dict]:
    """Batches forever, epoch after epoch (the loader moves to the next epoch by itself)."""
    while True:
        empty = True
        for batch in loader:
            empty = False
            yield batch
        if empty:
            raise TrainingInputError(f"the training split yields no full batch of {loader.dataset.batch_size} examples "
                                     "(too few or too short sequences for this batch size?)")


def describe_batch(batch: dict, stores: list[str], dataset: WindowDataset) -> str:
    """Every distinct shard of the batch, grouped by store: ``<store>: shards 'a', 'b'; <store2>: ...``."""
    pairs = sorted({(int(a), int(b)) for a, b in zip(batch["store"].tolist(), batch["shard"].tolist())})
    by_store: dict[int, list[str]] = {}
    for store, shard in pairs:
        by_store.setdefault(store, []).append(repr(dataset.shard_names[store][shard]))
    return "; ".join(f"{stores[store]}: shard{'s' if len(names) > 1 else ''} {', '.join(names)}"
                     for store, names in by_store.items())


def non_finite_inputs(batch: dict) -> list[str]:
    """Float tensors of the batch (and its volumes' origins and units) holding NaN or inf."""
    found = [key for key, value in batch.items()
             if isinstance(value, torch.Tensor) and value.is_floating_point() and not torch.isfinite(value).all()]
    volumes = batch.get("volumes")
    for field in ("origins", "units"):
        value = getattr(volumes, field, None)
        if isinstance(value, torch.Tensor) and not torch.isfinite(value).all():
            found.append(f"volumes.{field}")
    return found


def train(config: Config, options: RunOptions, log=print) -> dict:
    """Run (or resume) training; returns a summary (last losses, steps, seconds, checkpoint).

    Resuming (``options.resume``) continues from the latest checkpoint in ``options.out`` with
    ``config``: the model section and :data:`RESUME_FIXED_KEYS` must match the checkpoint's
    (:func:`resume_config`); every other key takes the given value, and each change against the
    checkpoint's config is logged. A changed learning-rate schedule (:data:`SCHEDULE_KEYS`)
    continues at the resumed iteration of the new schedule. With no change the run continues
    exactly as if uninterrupted.

    Raises :class:`TrainingInputError` for unusable inputs (found before the first iteration)
    and :class:`TrainingError` when training itself fails (non-finite loss, a bad shard met).
    """
    device = resolve_device(options.device)
    rank, world, device = init_distributed(device)
    main = rank == 0
    t = config.train
    out = Path(options.out)
    payload, changed = None, {}
    if options.resume:
        path = latest_checkpoint(out)
        if path is None:
            raise TrainingInputError(f"--resume: no checkpoint in {out / 'checkpoints'}")
        payload = load_checkpoint(path)
        try:
            saved = Config.from_dict(payload["config"], saved=True)
        except MobError as exc:
            raise TrainingInputError(f"{path}: its config does not read: {exc}") from None
        config, changed = resume_config(saved, config, path)
        t = config.train
    torch.manual_seed(t.seed + rank)
    np.random.seed(t.seed + rank)
    random.seed(t.seed + rank)
    generator = torch.Generator(device="cpu").manual_seed(t.seed * 1000 + rank)

    try:
        dataset = WindowDataset(options.stores, split="train", rollout=t.rollout_steps, batch_size=t.batch_size,
                                buffer_size=max(t.batch_size * 8, 2048), goal_horizon=t.goal_horizon,
                                goal_keep_prob=t.goal_keep_prob, goal_drop_all_prob=t.goal_drop_all_prob, seed=t.seed,
                                drop_last=True, rank=rank, world_size=world, skip_bad_shards=options.skip_bad_shards)
        stats = payload["stats"] if payload else load_stats(options.stores)
    except MobError as exc:
        raise TrainingInputError(str(exc)) from exc
    loader = WindowLoader(dataset, num_workers=t.num_workers, pin_memory=device.type == "cuda")
    model = Controller(config.model, stats).to(device)
    optimizer = make_optimizer(model, config)
    scheduler = make_scheduler(optimizer, config)
    start = 0
    if payload:
        try:
            model.load_state_dict(payload["model"])
            optimizer.load_state_dict(payload["optimizer"])
            scheduler.load_state_dict(payload["scheduler"])
            loader.load_state_dict(payload["loader"])
            set_rng_state(payload["rng"], generator)
            start = int(payload["step"])
        except (RuntimeError, ValueError, KeyError, TypeError, AttributeError) as exc:
            first = (str(exc).strip().splitlines() or [""])[0]
            raise TrainingInputError(f"{path}: does not fit this run ({type(exc).__name__}: {first})") from exc
        if changed.keys() & set(SCHEDULE_KEYS):
            scheduler = schedule_at(optimizer, config, start)
        if main:
            listed = "; ".join(f"{key} {old!r} -> {new!r}" for key, (old, new) in changed.items())
            log(f"resuming {path} at iteration {start}; "
                + (f"changed against its config: {listed}" if changed else "config as in the checkpoint"))
    if options.compile:
        model.forward = torch.compile(model.forward)  # the network; the rollout around it stays eager
    runner: torch.nn.Module = Rollout(model, config)
    if world > 1:
        runner = torch.nn.parallel.DistributedDataParallel(runner, device_ids=[device.index] if device.type == "cuda" else None)
    writer = None
    if main and options.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tensorboard"))
        except ImportError:
            log("tensorboard is not installed: no TensorBoard logs (pip install tensorboard)")
    stop = t.iterations if options.max_steps is None else min(t.iterations, options.max_steps)
    from tqdm import tqdm

    bar = tqdm(total=stop, initial=start, desc="train", unit="it", disable=not (main and options.progress),
               file=sys.stderr, dynamic_ncols=True)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else contextlib.nullcontext()
    history: list[dict] = []
    seen, tick = 0, time.perf_counter()
    checkpoint = latest_checkpoint(out)

    def snapshot(step: int) -> Path:
        path = out / "checkpoints" / f"step-{step:07d}.pt"
        save_checkpoint(path, {
            "checkpoint_version": CHECKPOINT_VERSION, "step": step, "model": model.state_dict(),
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "loader": loader.state_dict(),
            "rng": rng_state(generator), "config": config.to_dict(), "feature_layout_version": FEATURE_LAYOUT_VERSION,
            "stats": {k: v.cpu() for k, v in stats.items()}, "code_version": code_version(), "stores": options.stores,
            "contact_rule": "+".join(sorted(contact_rules)),
        })
        return path

    stream = batches(loader)
    step = start
    # the foot-contact rule(s) of the windows trained on ("hard", "soft" or "hard+soft"): inference
    # recomputes fed-back contacts with it (features.advance's soft_contacts)
    contact_rules = set(str(payload.get("contact_rule", "")).split("+")) - {""} if payload else set()

    def kept() -> str:
        return f"; last good checkpoint: {checkpoint}" if checkpoint else "; no checkpoint was written yet"

    hint = "" if options.skip_bad_shards else " (--skip-bad-shards skips such shards)"
    try:
        while step < stop:
            try:
                loaded = next(stream)
                contact_rules.update("soft" if soft else "hard" for soft in loaded["soft_contacts"].unique().tolist())
                batch = to_device(loaded, device)
            except StoreError as exc:  # a shard with unreadable or non-finite windows, named by the loader
                raise TrainingError(f"{exc}{hint}{kept()}") from exc
            sampling = t.sampling_probability(step)
            model.train()

            def check(terms: dict[str, torch.Tensor]) -> None:
                if torch.isfinite(terms["total"]):
                    return
                where = describe_batch(batch, options.stores, dataset)
                bad = ", ".join(k for k, v in terms.items() if not torch.isfinite(v))
                inputs = non_finite_inputs(batch)
                said = (f"non-finite inputs in {', '.join(inputs)}" if inputs else
                        "its inputs are finite, so the model or the loss diverged (a lower train.lr may help)")
                raise TrainingError(f"non-finite loss at iteration {step + 1} ({bad}); {said}; "
                                    f"{batch['x'].shape[0]} examples from {where}{kept()}")

            record = train_iteration(runner, model, optimizer, batch, config, sampling, generator, autocast, check)
            scheduler.step()
            step += 1
            seen += batch["x"].shape[0]
            record.update(step=step, lr=optimizer.param_groups[0]["lr"], sampling=sampling)
            history.append(record)
            bar.update(1)
            if step % t.log_every == 0 or step == stop:
                rate = seen / max(time.perf_counter() - tick, 1e-9)
                seen, tick = 0, time.perf_counter()
                record["windows_per_s"] = rate
                bar.set_postfix(loss=f"{record['total']:.4f}", lr=f"{record['lr']:.1e}", p=f"{sampling:.2f}")
                if writer is not None:
                    for key, value in record.items():
                        if key != "step":
                            writer.add_scalar(f"train/{key}", value, step)
            if main and (step % t.checkpoint_every == 0 or step == stop):
                checkpoint = snapshot(step)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    return {"steps": step, "history": history, "checkpoint": checkpoint, "config": config, "rank": rank}
