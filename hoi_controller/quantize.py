"""Int8 inference on CPUs: the controller's linear layers as dynamically quantized int8.

:func:`int8_controller` copies a float32 :class:`~hoi_controller.model.Controller` with every
``nn.Linear`` (the input embeddings, the occupancy embedding, the feed-forward layers and the
head) replaced by PyTorch's dynamic int8 linear: weights quantized once per output channel,
activations per call, int8 products accumulated in int32 (fbgemm/oneDNN kernels, AVX2 and
newer). The attention projections stay float32 (``nn.MultiheadAttention`` keeps its own
weights), as do layer norms, the normalisation statistics and field regulation.

What it buys and costs (README "Measured figures"; 2-core Zen 3): the paper config's network
alone runs 1.3-1.4x faster at 64 agents, a whole engine step 1.1-1.3x (``bench/rollout.py
--precision int8``), which took ``hoi-serve`` at 64 paper-config agents from 4-5 missed ticks in
5 s to none (``bench/serve.py``). One step's output moves by about 2 % (relative RMS) against
float32 for the same inputs and noise; over 10 s rollouts of demo-tiny, ``hoi-eval --precision
int8`` moved the figures about as much as another noise seed does. It is an inference option
for serving many agents on a CPU (``--precision int8``); training, GPUs and the zoo's registered
metrics are float32.
"""

from __future__ import annotations

import copy
import warnings

import torch
from torch import nn

from hoi_controller.model import Controller

#: What ``--precision`` accepts.
PRECISIONS = ("float32", "int8")


def int8_controller(controller: Controller) -> Controller:
    """A copy of ``controller`` (float32, CPU) in eval mode with its linear layers dynamic int8."""
    from torch.ao.quantization import per_channel_dynamic_qconfig, quantize_dynamic

    device = next(controller.parameters()).device
    if device.type != "cpu":
        raise ValueError(f"int8 inference runs on the CPU; the controller is on {device}")
    source = copy.deepcopy(controller).eval()
    with torch.no_grad(), warnings.catch_warnings():
        # torch.ao's eager quantization is deprecated in favour of torchao, whose CPU int8 path needs
        # torch.compile to be fast; the pinned torch has it, and tests/test_quantize.py notices if not
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*quantized tensor creation functions.*")
        out = quantize_dynamic(source, {nn.Linear: per_channel_dynamic_qconfig}, dtype=torch.qint8)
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
