"""Controller weights as safetensors: tensors, a JSON header, nothing that runs on loading.

A weights file is one ``.safetensors`` file: the controller's ``state_dict`` (parameters and the
normalisation statistics, which :class:`~hoi_controller.model.Normalizer` keeps as buffers
``normalizer.{x,h,y}_{mean,std}``) as float32 tensors, and string metadata:

* ``format``: :data:`WEIGHTS_FORMAT`;
* ``config``: the resolved :class:`~hoi_controller.config.Config` as JSON (``Config.to_dict``);
* ``feature_layout_version``: the feature layout the network reads and writes;
* ``trained``: JSON ``{"step", "stores", "code_version"}`` of the run that made it.

Reading parses the safetensors header (JSON) and copies raw tensor bytes; there is no pickle
anywhere, so a hostile file can at worst be refused. Size is bounded before reading.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from hoi_controller.config import Config, ConfigError
from mob_builder.canonical.features import FEATURE_LAYOUT_VERSION, check_layout_version
from mob_builder.errors import MobError

WEIGHTS_FORMAT = "hoi-controller-weights-1"
#: Largest weights file read (bytes): the paper model is about 60 MB.
MAX_WEIGHTS_BYTES = 2 * 1024**3
WEIGHTS_SUFFIX = ".safetensors"
#: Most parameters (and buffers) a controller may have: the paper model has about 15 M; this
#: bound (2 GiB of float32) is checked on a ``meta``-device model before any memory is taken.
MAX_CONTROLLER_PARAMETERS = 2**29


class WeightsError(MobError, ValueError):
    """A weights file that cannot be read or used; the message names the file and the problem."""


@dataclass
class Weights:
    """A weights file read back: ``state`` (name -> tensor, CPU), ``config``, ``meta`` (the
    ``trained`` record) and the file ``path``."""

    state: dict[str, torch.Tensor]
    config: Config
    meta: dict
    path: Path


def write_weights(path: str | os.PathLike, state: dict[str, torch.Tensor], config: Config,
                  trained: dict | None = None) -> Path:
    """Write ``state`` (a controller ``state_dict``) and ``config`` to ``path``; atomic (written
    beside, then renamed)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in state.items()}
    meta = {"format": WEIGHTS_FORMAT, "config": json.dumps(config.to_dict(), sort_keys=True),
            "feature_layout_version": str(FEATURE_LAYOUT_VERSION),
            "trained": json.dumps(trained or {}, sort_keys=True, default=str)}
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.chmod(tmp, 0o644)  # shipped and shared: readable by all, like any other package file
    os.replace(tmp, path)
    return path


def read_weights(path: str | os.PathLike, max_bytes: int = MAX_WEIGHTS_BYTES) -> Weights:
    """The weights file at ``path``, checked: readable safetensors of this format, a valid
    config, this code's feature layout. Raises :class:`WeightsError` naming the file."""
    from safetensors import safe_open

    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise WeightsError(f"{path}: cannot read the weights file ({exc.strerror or exc})") from None
    if size > max_bytes:
        raise WeightsError(f"{path}: {size:,} bytes, more than the {max_bytes:,} a weights file may have")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:
            meta = handle.metadata() or {}
            state = {name: handle.get_tensor(name) for name in handle.keys()}
    except Exception as exc:  # safetensors' own errors: truncated, bad header, not safetensors
        first = (str(exc).strip().splitlines() or [""])[0]
        raise WeightsError(f"{path}: not a readable safetensors weights file ({type(exc).__name__}: {first})") from None
    if meta.get("format") != WEIGHTS_FORMAT:
        raise WeightsError(f"{path}: weights format {meta.get('format')!r}; this code reads {WEIGHTS_FORMAT!r}")
    try:
        fields = {name: json.loads(meta[name]) for name in ("config",)}
        fields["trained"] = json.loads(meta.get("trained", "{}"))
        for name, value in fields.items():
            if not isinstance(value, dict):
                raise WeightsError(f"{path}: weights metadata {name!r} must be a JSON object, "
                                   f"got {type(value).__name__}")
        config = Config.from_dict(fields["config"])
        trained = fields["trained"]
        layout = int(meta["feature_layout_version"])
    except (KeyError, ValueError, TypeError, ConfigError) as exc:
        if isinstance(exc, WeightsError):
            raise
        raise WeightsError(f"{path}: bad weights metadata ({type(exc).__name__}: {exc})") from None
    check_layout_version(layout, f"{path}: weights", WeightsError, "")
    return Weights(state=state, config=config, meta=trained, path=path)


def build_controller(state: dict[str, torch.Tensor], config: Config, where: str, device="cpu"):
    """A :class:`~hoi_controller.model.Controller` of ``config.model`` holding ``state``, in eval
    mode on ``device``; a state of another shape raises :class:`WeightsError` naming ``where``."""
    from hoi_controller.model import Controller

    check_state_fits(state, config.model, where)
    model = Controller(config.model)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = (str(exc).strip().splitlines() or [""])[0]
        raise WeightsError(f"{where}: the weights do not fit the model their config describes ({first})") from None
    return model.to(device).eval()


def check_state_fits(state: object, model_config, where: str) -> None:
    """Refuse (:class:`WeightsError` naming ``where``) a ``state`` (name -> tensor) whose names or
    shapes are not those of a controller of ``model_config``, or a config whose controller has
    more than :data:`MAX_CONTROLLER_PARAMETERS` values. The model is built on the ``meta``
    device (shapes only, no memory), so a config asking for a huge network costs nothing."""
    from hoi_controller.model import Controller

    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"{where}: the weights are not a mapping of names to tensors")
    with torch.device("meta"):
        expected = {k: tuple(v.shape) for k, v in Controller(model_config).state_dict().items()}
    total = sum(torch.Size(shape).numel() for shape in expected.values())
    if total > MAX_CONTROLLER_PARAMETERS:
        raise WeightsError(f"{where}: its config describes a controller of {total:,} values, more than "
                           f"the {MAX_CONTROLLER_PARAMETERS:,} allowed")
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if tuple(state[k].shape) != expected[k])
    if missing or unexpected or wrong:
        parts = [f"{label} {names[:3]}{' ...' if len(names) > 3 else ''}" for label, names in
                 (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)) if names]
        if wrong:
            k = wrong[0]
            parts.append(f"{k}: {tuple(state[k].shape)} in the file, {expected[k]} from the config")
        raise WeightsError(f"{where}: the weights do not fit the model their config describes ({'; '.join(parts)})")
