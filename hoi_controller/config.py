"""Configuration of the controller: model, losses and training, as frozen dataclasses.

Three flat sections (nanoGPT-style: few keys, commented defaults, no ``exec``):

* :class:`ModelConfig`: the network (paper section 3.4 and supplementary section C.1);
* :class:`LossConfig`: the weights of the training objective (paper section 3.5);
* :class:`TrainConfig`: optimiser, schedule, scheduled sampling and control-signal masking.

:class:`Config` bundles them. Named presets (:data:`PRESETS`): ``paper`` (the published
setting, our defaults), ``authors`` (the authors' public training code and ``config.yml``
where they differ from the paper) and ``tiny`` (d = 64, trains on 2 CPU cores in minutes). :func:`load_config` reads
an optional YAML file and then ``key=value`` overrides; unknown keys and wrongly typed values
raise :class:`ConfigError` naming the key. :meth:`Config.to_dict` / :meth:`Config.from_dict`
round-trip the resolved config through checkpoints.

Where the paper and the authors' public code disagree the paper is the default and the
code's value is named in the comment. :data:`DIFFERENCES` states, for every key where our
default differs from the paper or from the ``authors`` preset, what each says and why we chose
ours; :func:`differences_table` renders it for the README (kept current by a test, which also
fails when a default differs from ``authors`` without an entry).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from mob_builder.canonical.occupancy import OCCUPANCY_RULES
from mob_builder.errors import MobError


class ConfigError(MobError, ValueError):
    """A config file or override is malformed; the message names the key."""


def _positive(cfg: object, *names: str) -> None:
    for name in names:
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"{_section(cfg)}.{name} must be positive, got {getattr(cfg, name)}")


def _non_negative(cfg: object, *names: str) -> None:
    for name in names:
        if getattr(cfg, name) < 0:
            raise ConfigError(f"{_section(cfg)}.{name} must be >= 0, got {getattr(cfg, name)}")


def _at_most(cfg: object, **limits: int) -> None:
    for name, limit in limits.items():
        if getattr(cfg, name) > limit:
            raise ConfigError(f"{_section(cfg)}.{name} must be <= {limit}, got {getattr(cfg, name)}")


def _probability(cfg: object, *names: str) -> None:
    for name in names:
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ConfigError(f"{_section(cfg)}.{name} must be in [0, 1], got {getattr(cfg, name)}")


#: values of ``train.sampling_draw``
SAMPLING_DRAWS = ("rollout", "step")


def _section(cfg: object) -> str:
    return {cls: name for name, cls in SECTIONS.items()}.get(type(cfg), type(cfg).__name__)


#: Upper bounds on the controller's size (generous: the paper model is d 512, ff 2048, 2 + 1
#: layers, 8 heads): a config from an untrusted file must not be able to ask for an arbitrarily
#: large network before any of its tensors are checked.
MAX_MODEL_WIDTH = 4096  # d_model
MAX_MODEL_FF = 16384  # ff
MAX_MODEL_LAYERS = 32  # encoder_layers, decoder_layers (each)
MAX_MODEL_NOISE = 4096  # noise_dim
MAX_MODEL_HEADS = 64  # heads


@dataclass(frozen=True)
class ModelConfig:
    """The occupancy-conditioned controller (``hoi_controller.model.Controller``)."""

    d_model: int = 512  # token width d (paper: 512)
    heads: int = 8  # attention heads (paper: 8)
    encoder_layers: int = 2  # transformer encoder layers (paper: 2)
    decoder_layers: int = 1  # query-decoder layers (paper: 1)
    ff: int = 2048  # feed-forward width (authors' code: 4 * d)
    dropout: float = 0.0  # attention / feed-forward dropout (authors' code: 0.0)
    noise_dim: int = 512  # Gaussian noise concatenated before the head (paper: d)
    # 1: one linear embedding of all 15,625 cells (paper: "one linear layer per input group");
    # 125: 5^3 patches of 5^3 cells, one token each (option).
    occupancy_tokens: int = 1
    use_occupancy: bool = True  # False: "Ours w/o occupancy" (no occupancy token at all)
    field_regulation: bool = True  # False: "w/o FR"
    # "projection" (authors' code): remove part of the velocity's component toward each
    # occupied voxel; "velocity" (paper's formula read literally): scale the velocity down.
    field_direction: str = "projection"
    # multiplies the field's overall scale (authors' 6 / 15625); the supplementary reports a
    # weight of 0.1 trading penetration (PEN 15 -> 29) for less foot sliding (FS 8.1 -> 7.5 %).
    field_strength: float = 1.0
    # metres: the scene resolution the field sees (authors' 8 cm grid): each scene volume is
    # coarsened by round(field_unit / unit), a coarse voxel free if any of its voxels is;
    # 0 = the scene's own unit (4 cm in MOB). The penetration loss always reads the fine scene.
    field_unit: float = 0.08
    # how a canonical cell is marked solid (mob_builder.canonical.occupancy.canonical_occupancy):
    # "intersect" (paper: a cell is 1 "if it intersects scene occupancy"): any solid scene voxel
    # touching the cell; "centre" (authors' code): one lookup at the cell centre in the scene
    # coarsened to the 8 cm cell size. Training and inference both read this key.
    occupancy_rule: str = "intersect"

    def __post_init__(self) -> None:
        _positive(self, "d_model", "heads", "encoder_layers", "decoder_layers", "ff", "noise_dim")
        _at_most(self, d_model=MAX_MODEL_WIDTH, ff=MAX_MODEL_FF, encoder_layers=MAX_MODEL_LAYERS,
                 decoder_layers=MAX_MODEL_LAYERS, noise_dim=MAX_MODEL_NOISE, heads=MAX_MODEL_HEADS)
        if self.d_model % self.heads:
            raise ConfigError(f"model.d_model ({self.d_model}) must be a multiple of model.heads ({self.heads})")
        if self.occupancy_tokens not in (1, 125):
            raise ConfigError(f"model.occupancy_tokens must be 1 or 125, got {self.occupancy_tokens}")
        if self.field_direction not in ("projection", "velocity"):
            raise ConfigError(f"model.field_direction must be 'projection' or 'velocity', got {self.field_direction!r}")
        if self.occupancy_rule not in OCCUPANCY_RULES:
            raise ConfigError(f"model.occupancy_rule must be one of {', '.join(OCCUPANCY_RULES)}, "
                              f"got {self.occupancy_rule!r}")
        _probability(self, "dropout")
        _non_negative(self, "field_strength", "field_unit")


@dataclass(frozen=True)
class LossConfig:
    """``L = w_rot L1(rotations) + w_other L2(rest) + alpha L_pen + beta L_field`` (paper eq. 7)."""

    rotation_weight: float = 1.0  # L1 on the 6D rotation slices of y (authors' code: 1.0)
    other_weight: float = 1.0  # L2 (mean squared error) on the rest of y (authors' code: 2.0)
    penetration_weight: float = 2.0  # alpha (paper: 2)
    field_weight: float = 1.0  # beta (paper: 1)
    # inside L_field = ratio_weight (|dp_field| / |dp|)^2 + speed_weight |dp|^2; the paper adds
    # them with equal weight; authors' code: 0.2 and 10 (with beta = 1).
    field_ratio_weight: float = 1.0
    field_speed_weight: float = 1.0
    use_penetration: bool = True  # False: ablation "w/o L_pen" (still reported, detached)
    use_field: bool = True  # False: ablation "w/o L_field" (still reported, detached)

    def __post_init__(self) -> None:
        _non_negative(self, "rotation_weight", "other_weight", "penetration_weight", "field_weight",
                      "field_ratio_weight", "field_speed_weight")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, LR schedule, scheduled sampling and masking of the control signals."""

    batch_size: int = 256  # paper / authors' code
    iterations: int = 75_000  # paper
    lr: float = 1e-4  # initial learning rate (paper)
    lr_min: float = 1e-6  # eta_min of the cosine schedule (authors' code)
    # "adam" or "adamw". The authors' config.yml names AdamW, but their create_optimizer builds
    # torch.optim.Adam with weight_decay 1e-4 (L2 added to the gradient, not decoupled decay).
    optimizer: str = "adam"
    weight_decay: float = 0.0  # authors' code: 1e-4 (with Adam); the paper states none
    grad_clip: float = 1.0  # max global grad norm, 0 = off (our choice; not stated; authors' code: off)
    iterations_per_epoch: int = 500  # authors' code: an "epoch" is 500 iterations
    restart_epochs: int = 10  # T0 of cosine warm restarts, in epochs (authors' code)
    restart_mult: int = 2  # Tmult (authors' code)
    rollout_steps: int = 4  # K steps of scheduled sampling per iteration (paper)
    # True (authors' code): zero_grad / backward / step after each of the K rollout steps, so an
    # iteration is K optimiser updates; False: one update on the loss averaged over the K steps.
    update_every_rollout_step: bool = True
    sampling_max_prob: float = 0.8  # prob. of feeding back the model's own output (paper)
    sampling_ramp_epochs: int = 30  # ... reached linearly after this many epochs (paper)
    # "rollout" (authors' code): each sample is drawn once per iteration to be fed its own
    # predictions over the whole rollout or never; "step": redrawn before every step.
    sampling_draw: str = "rollout"
    # authors' DROP_VOX: at every training step, the occupancy input's cells above a height drawn
    # uniformly between the higher foot and the highest joint are cleared (the field and the
    # penetration loss still see the whole scene); the paper does not mention it.
    occupancy_height_dropout: bool = False
    goal_keep_prob: float = 0.5  # each goal joint (root, wrists, feet) kept with this prob.
    goal_drop_all_prob: float = 0.2  # ... and the whole goal masked with this prob.
    goal_horizon: int = 30  # goal taken 1..30 steps (3 s) after the window (loader)
    occupancy_mask_prob: float = 0.2  # whole occupancy masked (paper: "randomly"; our rate)
    seed: int = 0
    num_workers: int = 2  # DataLoader workers
    log_every: int = 50  # iterations between log lines
    checkpoint_every: int = 5_000  # iterations between checkpoints

    def __post_init__(self) -> None:
        _positive(self, "batch_size", "iterations", "iterations_per_epoch", "restart_epochs",
                  "restart_mult", "rollout_steps", "goal_horizon", "log_every", "checkpoint_every")
        _non_negative(self, "lr", "lr_min", "weight_decay", "grad_clip", "sampling_ramp_epochs", "num_workers")
        _probability(self, "sampling_max_prob", "goal_keep_prob", "goal_drop_all_prob", "occupancy_mask_prob")
        if self.sampling_draw not in SAMPLING_DRAWS:
            raise ConfigError(f"train.sampling_draw must be one of {', '.join(SAMPLING_DRAWS)}, "
                              f"got {self.sampling_draw!r}")
        if self.optimizer not in ("adam", "adamw"):
            raise ConfigError(f"train.optimizer must be 'adam' or 'adamw', got {self.optimizer!r}")
        if self.lr_min > self.lr:
            raise ConfigError(f"train.lr_min ({self.lr_min}) exceeds train.lr ({self.lr})")

    @property
    def restart_iterations(self) -> int:
        """T0 of ``CosineAnnealingWarmRestarts`` in iterations (5,000 in the paper setting)."""
        return self.restart_epochs * self.iterations_per_epoch

    def sampling_probability(self, iteration: int) -> float:
        """Scheduled-sampling probability at ``iteration``: linear 0 -> max over the ramp epochs."""
        if self.sampling_ramp_epochs == 0:
            return self.sampling_max_prob
        epoch = iteration / self.iterations_per_epoch
        return self.sampling_max_prob * min(1.0, epoch / self.sampling_ramp_epochs)


@dataclass(frozen=True)
class Config:
    """The whole run: ``model``, ``loss`` and ``train`` sections."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, dict[str, object]]:
        """Plain nested dict (YAML/JSON/checkpoint friendly)."""
        return {name: dataclasses.asdict(getattr(self, name)) for name in SECTIONS}

    @classmethod
    def from_dict(cls, data: dict, saved: bool = False) -> Config:
        """Inverse of :meth:`to_dict`; missing keys keep their defaults, unknown keys raise.

        ``saved``: ``data`` is the config of a run written by earlier code (a checkpoint's): a key
        it lacks that :data:`LEGACY_VALUES` names takes the value that run trained with, not today's default.
        """
        values = _flatten(data, "config")
        if saved:
            values = {key: value for key, value in LEGACY_VALUES.items() if key not in values} | values
        return _apply(cls(), values)


SECTIONS: dict[str, type] = {"model": ModelConfig, "loss": LossConfig, "train": TrainConfig}

#: How runs were trained before these keys existed (a checkpoint's config without one of them
#: trained so): one update per batch on the averaged loss, the self-feeding draw redone every step.
LEGACY_VALUES: dict[str, object] = {"train.update_every_rollout_step": False, "train.sampling_draw": "step"}

#: The authors' public training code and configs/config.yml (HaowenHou/Motion-Occupancy-Base)
#: where they differ from the paper's setting; see :data:`DIFFERENCES`.
AUTHORS = Config(
    model=ModelConfig(occupancy_rule="centre"),
    loss=LossConfig(other_weight=2.0, field_ratio_weight=0.2, field_speed_weight=10.0),
    train=TrainConfig(weight_decay=1e-4, occupancy_height_dropout=True, grad_clip=0.0),
)

#: Named starting points. ``tiny`` keeps every mechanism but is small enough for CPU tests.
PRESETS: dict[str, Config] = {
    "paper": Config(),
    "authors": AUTHORS,
    "tiny": Config(
        model=ModelConfig(d_model=64, heads=2, ff=128, noise_dim=64),
        # about 0.7 s per iteration (4 rollout steps, batch 64) on 2 CPU cores: ~12 minutes
        train=TrainConfig(batch_size=64, iterations=1_000, lr=1e-3, lr_min=1e-5, iterations_per_epoch=100,
                          restart_epochs=2, sampling_ramp_epochs=5, log_every=20, checkpoint_every=250),
    ),
}


@dataclass(frozen=True)
class Difference:
    """One place where our default (the ``paper`` preset) departs from the paper or the authors' code.

    ``paper``: what the paper says (``"-"``: it says nothing); ``authors``: what their code does,
    in words, when the ``authors`` preset cannot express it (otherwise the preset's value is shown);
    ``why``: the reason for our default.
    """

    paper: str
    why: str
    authors: str = ""


#: Every key where the ``paper`` preset differs from the paper's text or from the ``authors``
#: preset (a test checks that each key differing between the two presets is listed), plus the
#: training-loop rules of the authors' code that are not config keys (keys in parentheses).
DIFFERENCES: dict[str, Difference] = {
    "model.occupancy_rule": Difference(
        "a cell is 1 if it intersects scene occupancy",
        "the paper's wording; a centre lookup misses thin solid that crosses a cell off its centre"),
    "loss.other_weight": Difference(
        "L2 on the rest, unweighted", "the paper's equation; the authors' 2.0 is an option"),
    "loss.field_ratio_weight": Difference(
        "ratio² + speed², equal weights", "the paper's equation"),
    "loss.field_speed_weight": Difference(
        "ratio² + speed², equal weights", "the paper's equation"),
    "train.weight_decay": Difference(
        "-", "the paper states no weight decay; the authors' Adam (not AdamW, whatever their config names) "
        "adds 1e-4 L2 to the gradient"),
    "train.occupancy_height_dropout": Difference(
        "-", "not in the paper; an augmentation of the authors' code, kept as an option to compare"),
    "train.update_every_rollout_step": Difference(
        "- (4-step rollouts, 75k iterations)",
        "the rule of the authors' code, so presumably the one the paper's numbers came from: "
        "75k batches are 300k updates"),
    "train.sampling_draw": Difference(
        "- (probability of feeding back rises 0 -> 0.8)",
        "the authors' rule: a sample is self-fed over its whole rollout or not at all, so full "
        "4-step self-fed chains happen at the scheduled rate"),
    "train.occupancy_mask_prob": Difference(
        "control signals randomly masked", "the paper gives no rate; 0.2 is ours (the `authors` preset keeps it, "
        "so that one model serves runs with and without occupancy)",
        authors="never masked (only DROP_VOX's height dropout)"),
    "train.goal_keep_prob": Difference(
        "control signals randomly masked, partial goals allowed", "our rate (kept by the `authors` preset): one model serves any subset of goal joints",
        authors="never masked (DROP_TGT 0)"),
    "train.goal_drop_all_prob": Difference(
        "control signals randomly masked, empty goal allowed", "our rate", authors="never masked (DROP_TGT 0)"),
    "train.grad_clip": Difference(
        "-", "our choice (the paper states none): bounds any single update"),
    "train.sampling_ramp_epochs": Difference(
        "0 -> 0.8 over 30 epochs", "the same ramp, linear per iteration",
        authors="per epoch of 500 iterations: linspace(0, 0.8, 30), one value per epoch"),
    "train.restart_epochs": Difference(
        "cosine annealing with warm restarts", "the same curve stepped per iteration",
        authors="scheduler stepped once per epoch of 500 iterations (piecewise-constant lr)"),
    "(foot contacts)": Difference(
        "binary, foot below 5 cm", "four joints (ankles and feet) measured above their standing height, so "
        "a flat foot reads 0 cm; `mob-builder windows --soft-contacts` adds the 0.5 band",
        authors="the two foot joints' raw heights: 1 below 5 cm, 0.5 to 10 cm; in rollouts recomputed from the "
        "predicted heights (as ours are, with the windows' rule)"),
    "(heading in rollouts)": Difference(
        "predicted root angular velocity moves the character",
        "the same: integrated from the predicted angular velocity (features.advance)",
        authors="integrated from the predicted heading change (cos, sin)"),
}


def _shown(value: object) -> str:
    return repr(value) if isinstance(value, str) else str(value)


def differences_table() -> str:
    """:data:`DIFFERENCES` as a Markdown table: key, ours (``paper`` preset), the paper, the authors'
    code (the ``authors`` preset's value, or the entry's words), why."""
    ours, authors = _flat_values(PRESETS["paper"]), _flat_values(PRESETS["authors"])
    rows = ["| key | ours (`paper` preset) | paper | authors' code | why ours |", "|---|---|---|---|---|"]
    for key, d in DIFFERENCES.items():
        mine = f"`{_shown(ours[key])}`" if key in ours else "-"
        theirs = d.authors or (f"`{_shown(authors[key])}` (`authors` preset)" if key in authors else "-")
        rows.append(f"| `{key}` | {mine} | {d.paper} | {theirs} | {d.why} |")
    return "\n".join(rows)


def _flat_values(config: Config) -> dict[str, object]:
    return {f"{section}.{key}": value for section, values in config.to_dict().items() for key, value in values.items()}


def load_config(path: str | Path | None = None, overrides: typing.Iterable[str] = (),
                preset: str | None = None) -> Config:
    """Resolve a config: preset, then the YAML file at ``path``, then ``key=value`` overrides.

    The YAML file holds optional ``preset: NAME`` and ``model:``/``loss:``/``train:`` mappings.
    An override key is ``section.name`` (``model.d_model=64``) or a bare ``name`` when exactly
    one section has it; the value is parsed as YAML (``true``, ``64``, ``1.0e-4``, ``adamw``).
    ``preset`` (argument) wins over the file's ``preset``; the default is ``paper``.
    """
    values: dict[str, object] = {}
    file_preset = None
    if path is not None:
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the config file ({exc.strerror or exc})") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: top level must be a mapping of sections")
        data = dict(data)
        file_preset = data.pop("preset", None)
        values = _flatten(data, str(path))
    name = preset or file_preset or "paper"
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r} is not key=value")
        values[_resolve_key(key.strip())] = yaml.safe_load(raw) if raw.strip() else raw
    return _apply(PRESETS[name], values)


# --- internals -------------------------------------------------------------------------------


def _flatten(data: dict, where: str) -> dict[str, object]:
    """``{"model": {"d_model": 64}}`` -> ``{"model.d_model": 64}``; unknown sections raise."""
    flat = {}
    for section, entries in data.items():
        if section not in SECTIONS:
            raise ConfigError(f"{where}: unknown section {section!r}; known: {', '.join(SECTIONS)}")
        if entries is None:
            continue
        if not isinstance(entries, dict):
            raise ConfigError(f"{where}: section {section!r} must be a mapping")
        for key, value in entries.items():
            flat[f"{section}.{key}"] = value
    return flat


def _resolve_key(key: str) -> str:
    if "." in key:
        return key
    owners = [s for s, cls in SECTIONS.items() if key in {f.name for f in dataclasses.fields(cls)}]
    if len(owners) != 1:
        raise ConfigError(f"unknown config key {key!r}" if not owners
                          else f"config key {key!r} is ambiguous; use one of {[f'{s}.{key}' for s in owners]}")
    return f"{owners[0]}.{key}"


def _apply(base: Config, values: dict[str, object]) -> Config:
    """``base`` with the dotted ``values`` replaced, each checked against its field's type."""
    changes: dict[str, dict[str, object]] = {name: {} for name in SECTIONS}
    for dotted, value in values.items():
        section, _, name = dotted.partition(".")
        if section not in SECTIONS:
            raise ConfigError(f"unknown config key {dotted!r}")
        hints = typing.get_type_hints(SECTIONS[section])
        if name not in hints:
            raise ConfigError(f"unknown config key {dotted!r}")
        changes[section][name] = _coerce(dotted, value, hints[name])
    return Config(**{s: dataclasses.replace(getattr(base, s), **changes[s]) for s in SECTIONS})


def _coerce(key: str, value: object, kind: type) -> object:
    if kind is bool:
        if isinstance(value, bool):
            return value
    elif kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif kind is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
    elif kind is str:
        if isinstance(value, str):
            return value
    raise ConfigError(f"config key {key!r} needs a {kind.__name__}, got {value!r} ({type(value).__name__})")
