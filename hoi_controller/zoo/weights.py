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
        config = Config.from_dict(json.loads(meta["config"]))
        trained = json.loads(meta.get("trained", "{}"))
        layout = int(meta["feature_layout_version"])
    except (KeyError, ValueError, TypeError, ConfigError) as exc:
        raise WeightsError(f"{path}: bad weights metadata ({type(exc).__name__}: {exc})") from None
    check_layout_version(layout, f"{path}: weights", WeightsError, "")
    return Weights(state=state, config=config, meta=trained, path=path)


def build_controller(state: dict[str, torch.Tensor], config: Config, where: str, device="cpu"):
    """A :class:`~hoi_controller.model.Controller` of ``config.model`` holding ``state``, in eval
    mode on ``device``; a state of another shape raises :class:`WeightsError` naming ``where``."""
    from hoi_controller.model import Controller

    model = Controller(config.model)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = (str(exc).strip().splitlines() or [""])[0]
        raise WeightsError(f"{where}: the weights do not fit the model their config describes ({first})") from None
    return model.to(device).eval()
