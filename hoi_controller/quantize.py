"""Int8 inference on CPUs: the controller's heavy linear layers as dynamically quantized int8.

:func:`int8_controller` copies a float32 :class:`~hoi_controller.model.Controller` with the
occupancy embedding and the feed-forward layers (:func:`quantized_layers`: most of its
arithmetic) replaced by PyTorch's dynamic int8 linear: weights quantized once per output channel,
activations once per call for the whole batch, int8 products accumulated in int32 (fbgemm/oneDNN
kernels, AVX2 and newer). The input embeddings, the attention projections, the head, layer norms,
the normalisation statistics and field regulation stay float32.

What it buys and costs (README "Measured figures"; 2-core Zen 3): the paper config's network
runs 1.3-1.6x faster, a whole engine step 1.2-1.3x (1 to 128 agents, ``bench/rollout.py
--precision int8``), and one step's output moves by about 0.6 % (relative RMS) against float32
for the same inputs and noise (``tests/test_quantize.py`` bounds it at 2 %); over 10 s rollouts of demo-tiny, ``hoi-eval
--precision int8`` moved the mean figures of three seeds by less than float32's own range over
those seeds (DT 247 against 226 cm, range 202-239), all a little worse. One agent's inputs
can coarsen the others' int8 arithmetic only within the bound a layer norm sets (a goal 10 km
away moves the other rows about as much as int8 itself does; with every linear layer int8 it
moved them by 65 %). It is an inference option for serving many agents on a CPU (``--precision int8``);
training, GPUs and the zoo's registered metrics are float32.
"""

from __future__ import annotations

import copy
import warnings

import torch
from torch import nn

from hoi_controller.model import Controller

#: What ``--precision`` accepts.
PRECISIONS = ("float32", "int8")


def quantized_layers(controller: Controller) -> list[str]:
    """Names of the linear layers :func:`int8_controller` makes int8: those whose inputs are bounded
    whatever the agents do, because one activation scale serves the whole batch (every agent of
    every session in ``hoi-serve``): the occupancy embedding (0/1 cells) and the feed-forward
    layers of the encoder and decoder (after a layer norm). The embeddings of state, history and
    goal and the head see raw inputs (a goal 10 km away) and stay float32, so that no agent's
    input can coarsen another's arithmetic."""
    names = ["occupancy_embed"] if getattr(controller, "occupancy_embed", None) is not None else []
    for i in range(len(controller.encoder.layers)):
        names += [f"encoder.layers.{i}.linear1", f"encoder.layers.{i}.linear2"]
    for i, layer in enumerate(controller.decoder):
        names += [f"decoder.{i}.ff.{k}" for k, m in enumerate(layer.ff) if isinstance(m, nn.Linear)]
    return names


def int8_controller(controller: Controller) -> Controller:
    """A copy of ``controller`` (float32, CPU) in eval mode with :func:`quantized_layers` dynamic int8."""
    from torch.ao.quantization import per_channel_dynamic_qconfig, quantize_dynamic

    device = next(controller.parameters()).device
    if device.type != "cpu":
        raise ValueError(f"int8 inference runs on the CPU; the controller is on {device}")
    source = copy.deepcopy(controller).eval()
    source.__dict__.pop("_columns_cache", None)  # the float embedding's columns: int8 never reads them
    with torch.no_grad(), warnings.catch_warnings():
        # torch.ao's eager quantization is deprecated in favour of torchao, whose CPU int8 path needs
        # torch.compile to be fast; the pinned torch has it, and tests/test_quantize.py notices if not
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*quantized tensor creation functions.*")
        spec = {name: per_channel_dynamic_qconfig for name in quantized_layers(source)}
        out = quantize_dynamic(source, spec, dtype=torch.qint8)
    for layer in out.encoder.layers:
        # the encoder layer's fused fast path reads ``linear1.weight`` as a tensor, which a quantized
        # linear does not have: take the plain path (same result, the quantized feed-forward)
        layer.activation_relu_or_gelu = 0
    for p in out.parameters():
        p.requires_grad_(False)
    return out


def is_int8(controller: nn.Module) -> bool:
    """Whether ``controller``'s linear layers are int8 (made by :func:`int8_controller`)."""
    from torch.ao.nn.quantized.dynamic import Linear as DynamicLinear

    return any(isinstance(m, DynamicLinear) for m in controller.modules())
