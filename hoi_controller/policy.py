"""A trained controller ready to run: :func:`load_policy` is the ONE loading entry point.

A training checkpoint (``hoi-train``'s ``checkpoints/step-*.pt``) is enough to run: it carries
the resolved config, the feature-layout version and the normalisation statistics, so
generation needs no store. The file is read with ``torch.load(weights_only=True)`` (never
code) through :func:`hoi_controller.train.load_checkpoint`, which checks the checkpoint format
and the feature layout; every problem becomes one :class:`PolicyError` naming the file.
A ``.safetensors`` weights file (:mod:`hoi_controller.zoo.weights`) or a zoo name (``demo-tiny``,
:mod:`hoi_controller.zoo`: sha256-verified, downloaded first when not local) loads the same way,
with no pickle at all.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import torch

from hoi_controller.config import Config
from hoi_controller.model import Controller
from mob_builder.errors import MobError

#: Largest checkpoint file read (bytes): a paper-sized controller with its optimiser state is
#: about 100 MB; anything far larger is not one of ours and is refused before reading it.
MAX_CHECKPOINT_BYTES = 4 * 1024**3


class PolicyError(MobError, ValueError):
    """A policy cannot be loaded (missing file, not a checkpoint, other feature layout...)."""


@dataclass
class Policy:
    """A controller in eval mode on its device, with the config it was trained with.

    ``source``: the path (or name) it was loaded from; ``sha256``: hex digest of that file;
    ``soft_contacts``: the foot-contact rule of the windows it was trained on was "soft" (the
    authors' 1 / 0.5 / 0; "hard" or unrecorded: 0 / 1), which inference uses for start states and
    for the contacts :func:`~mob_builder.canonical.features.advance` recomputes. ``precision``:
    ``float32``, or ``int8`` (the occupancy embedding and feed-forward layers in int8 for CPU
    inference, :mod:`hoi_controller.quantize`).
    """

    controller: Controller
    config: Config
    source: str
    sha256: str
    soft_contacts: bool = False
    precision: str = "float32"

    @property
    def device(self) -> torch.device:
        return next(self.controller.parameters()).device


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_policy(source: str | Path, device: str | torch.device = "cpu", precision: str = "float32") -> Policy:
    """The policy at ``source``, on ``device`` (eval mode, no grad): a training checkpoint
    (``.pt``), a weights file (``.safetensors``, :mod:`hoi_controller.zoo.weights`) or the name
    of a zoo model (``demo-tiny``: its verified weights, downloaded first when not local).
    ``precision`` ``int8`` quantizes its heavy linear layers for CPU inference (:mod:`hoi_controller.quantize`).

    Raises :class:`PolicyError` (naming the file) for a missing or oversized file, a file that
    is not a readable hoi-train checkpoint or weights file, one of another feature layout, or
    one whose config or weights do not make a controller; a zoo name whose weights fail their
    sha256 check raises the zoo's error as a :class:`PolicyError`.
    """
    from hoi_controller.quantize import PRECISIONS, int8_controller

    if precision not in PRECISIONS:
        raise PolicyError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}")
    if precision == "int8" and str(device) != "cpu":
        raise PolicyError(f"precision int8 runs on the CPU, not on {device}: use float32 there")
    path = Path(source)
    name = None
    if not path.exists():
        from hoi_controller import zoo

        if zoo.is_zoo_name(str(source)):
            name = str(source)
            try:
                path = zoo.resolve(name)
            except MobError as exc:
                raise PolicyError(str(exc)) from None
    if not path.is_file():
        raise PolicyError(f"{path}: no such checkpoint file (nor a zoo model; `hoi-zoo list` names them)")
    size = path.stat().st_size
    if size > MAX_CHECKPOINT_BYTES:
        raise PolicyError(f"{path}: {size:,} bytes, over the {MAX_CHECKPOINT_BYTES:,}-byte limit for a checkpoint")
    controller, config, contact_rule = _from_weights(path) if path.suffix == ".safetensors" else _from_checkpoint(path)
    try:
        controller = controller.to(device).eval()
    except (RuntimeError, AssertionError) as exc:
        raise PolicyError(f"{path}: cannot move the controller to {device}: {exc}") from None
    for p in controller.parameters():
        p.requires_grad_(False)
    if precision == "int8":
        controller = int8_controller(controller)
    rules = set(contact_rule.split("+")) - {""}
    return Policy(controller=controller, config=config, source=name or str(path), sha256=file_sha256(path),
                  soft_contacts=rules == {"soft"}, precision=precision)


def _from_weights(path: Path) -> tuple[Controller, Config, str]:
    """A safetensors weights file: parsed, never unpickled. Returns the controller, its config and
    the windows' contact rule recorded when it was exported ("" when not recorded)."""
    from hoi_controller.zoo.weights import WeightsError, build_controller, read_weights

    try:
        weights = read_weights(path)
        controller = build_controller(weights.state, weights.config, str(path))
        return controller, weights.config, str(weights.meta.get("contact_rule", "") or "")
    except WeightsError as exc:
        raise PolicyError(str(exc)) from None


def _from_checkpoint(path: Path) -> tuple[Controller, Config, str]:
    """A training checkpoint, read with ``weights_only=True``: controller, config, contact rule."""
    from hoi_controller.train import TrainingError, load_checkpoint

    try:
        payload = load_checkpoint(path)
    except TrainingError as exc:
        raise PolicyError(str(exc)) from None
    try:
        config = Config.from_dict(payload["config"])
    except (MobError, TypeError, ValueError, AttributeError) as exc:
        raise PolicyError(f"{path}: its config does not read: {exc}") from None
    from hoi_controller.zoo.weights import WeightsError, check_state_fits

    try:
        check_state_fits(payload.get("model"), config.model, str(path))
    except WeightsError as exc:
        raise PolicyError(str(exc)) from None
    try:
        controller = Controller(config.model, payload["stats"])
        controller.load_state_dict(payload["model"])
    except (RuntimeError, ValueError, KeyError, TypeError) as exc:
        first = (str(exc).strip().splitlines() or [""])[0]
        raise PolicyError(f"{path}: its weights do not fit its config ({type(exc).__name__}: {first})") from None
    return controller, config, str(payload.get("contact_rule", "") or "")
