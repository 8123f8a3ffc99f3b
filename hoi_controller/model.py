"""The occupancy-conditioned controller (paper section 3.4): ``y_t = G(h_t, x_t, c_t)``.

One step at 10 FPS. Every input group gets one linear embedding to a ``d``-wide token plus a
learned type embedding; a transformer encoder mixes the tokens; a learnable query attends to
them (query decoder); Gaussian noise (``noise_dim``) is concatenated; a linear head gives the
prediction. Tokens (``B`` batch, ``d`` width)::

    x [B, 269] state --------------> 1 token     (STATE_LAYOUT, normalised)
    h [B, 37] history -------------> 1 token     (HISTORY_LAYOUT, normalised)
    goal [B, 15] + goal_mask [B, 5] -> 1 token   (5 joints x 3, m, canonical frame of t)
    occupancy [B, 15625] + mask [B] -> 1 token or 125 patch tokens (config.occupancy_tokens)

Masks follow the loader (``hoi_controller.data``): **True = given**, False = masked (absent,
hidden from the model). A masked goal part is replaced by zeros and marked by a learned
per-part embedding; masked occupancy is replaced by a learned "no occupancy" token. Either
way the output does not depend on the masked values at all.

:meth:`Controller.forward` is the network (normalised ``y [B, 284]``, TARGET_LAYOUT);
:meth:`Controller.predict` adds field regulation (``hoi_controller.field``, on the batch's
scene volumes) when the config enables it, using the normalisation statistics held by
:class:`Normalizer`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from hoi_controller.config import ModelConfig
from hoi_controller.field import FIELD, FieldOutput, regulate
from mob_builder.canonical.features import GOAL_PARTS, GOAL_WIDTH, HISTORY_LAYOUT, STATE_LAYOUT, TARGET_LAYOUT
from mob_builder.canonical.occupancy import CELLS, NUM_CELLS
from mob_builder.canonical.volumes import SceneVolumes

PATCH = 5  # cells per patch edge in the 125-token occupancy mode (5^3 patches of 5^3 cells)
#: CPU inference embeds occupancy sparsely up to this batch, for widths from SPARSE_EMBED_WIDTH
#: (:meth:`Controller._embed_cells`; measured crossover: 16 rows at d = 512, none at d = 64)
SPARSE_EMBED_ROWS = 8
SPARSE_EMBED_WIDTH = 256
STD_FLOOR = 1e-6  # features with a smaller std are left unscaled (std taken as 1)


class Normalizer(nn.Module):
    """Per-feature mean and std of ``x``, ``h``, ``y`` (the store's ``stats/`` group), as buffers.

    ``stats``: dict with ``x_mean, x_std [269]``, ``h_mean, h_std [37]``, ``y_mean, y_std [284]``
    (any array-like); missing -> identity. Stds below :data:`STD_FLOOR` (constant features,
    e.g. the current root's x, y which are 0 by construction) are replaced by 1.
    """

    WIDTHS = {"x": STATE_LAYOUT.width, "h": HISTORY_LAYOUT.width, "y": TARGET_LAYOUT.width}

    def __init__(self, stats: dict | None = None) -> None:
        super().__init__()
        for name, width in self.WIDTHS.items():
            self.register_buffer(f"{name}_mean", torch.zeros(width))
            self.register_buffer(f"{name}_std", torch.ones(width))
        if stats is not None:
            self.load(stats)

    @torch.no_grad()
    def load(self, stats: dict) -> None:
        for name, width in self.WIDTHS.items():
            mean = torch.as_tensor(stats[f"{name}_mean"], dtype=torch.float32).reshape(-1)
            std = torch.as_tensor(stats[f"{name}_std"], dtype=torch.float32).reshape(-1)
            if mean.numel() != width or std.numel() != width:
                raise ValueError(f"stats {name}_mean/{name}_std need {width} values, got {mean.numel()}/{std.numel()}")
            getattr(self, f"{name}_mean").copy_(mean)
            getattr(self, f"{name}_std").copy_(torch.where(std < STD_FLOOR, torch.ones_like(std), std))

    def normalise(self, name: str, value: torch.Tensor) -> torch.Tensor:
        return (value - getattr(self, f"{name}_mean")) / getattr(self, f"{name}_std")

    def denormalise(self, name: str, value: torch.Tensor) -> torch.Tensor:
        return value * getattr(self, f"{name}_std") + getattr(self, f"{name}_mean")


class QueryDecoderLayer(nn.Module):
    """A learnable-query transformer decoder layer: cross-attention, then feed-forward (post-LN).

    ``query [B, 1, d]`` attends to ``memory [B, n, d]``; a single query has no use for
    self-attention, so there is none (as in the authors' code).
    """

    def __init__(self, d: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Dropout(dropout), nn.Linear(ff, d), nn.Dropout(dropout))
        self.norm2 = nn.LayerNorm(d)

    def forward(self, query: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        query = self.norm1(query + self.attn(query, memory, memory, need_weights=False)[0])  # [B, 1, d]
        return self.norm2(query + self.ff(query))  # [B, 1, d]


@dataclass
class Prediction:
    """Output of :meth:`Controller.predict`.

    y ``[B, 284]`` normalised prediction after field regulation (TARGET_LAYOUT);
    y_network ``[B, 284]`` the network's output before it; field: what the field did, or
    None when regulation is off or no scene volumes were given.
    """

    y: torch.Tensor
    y_network: torch.Tensor
    field: FieldOutput | None


class Controller(nn.Module):
    """The controller network (see the module docstring); ``stats`` as for :class:`Normalizer`."""

    def __init__(self, config: ModelConfig, stats: dict | None = None) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        self.normalizer = Normalizer(stats)
        self.x_embed = nn.Linear(STATE_LAYOUT.width, d)
        self.h_embed = nn.Linear(HISTORY_LAYOUT.width, d)
        self.goal_embed = nn.Linear(GOAL_WIDTH, d)
        self.goal_masked = nn.Parameter(torch.randn(GOAL_PARTS, d) * 0.02)  # added per masked part
        self.type_embed = nn.Parameter(torch.randn(4, d) * 0.02)  # x, h, goal, occupancy
        if config.use_occupancy:
            if config.occupancy_tokens == 1:
                self.occupancy_embed = nn.Linear(NUM_CELLS, d)
                self.patch_embed = None
            else:
                self.occupancy_embed = nn.Linear(PATCH**3, d)
                self.patch_embed = nn.Parameter(torch.randn(config.occupancy_tokens, d) * 0.02)
            self.no_occupancy = nn.Parameter(torch.randn(1, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, config.heads, config.ff, config.dropout, activation="gelu",
                                           batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, config.encoder_layers, enable_nested_tensor=False)
        self.query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.decoder = nn.ModuleList(QueryDecoderLayer(d, config.heads, config.ff, config.dropout)
                                     for _ in range(config.decoder_layers))
        self.head = nn.Linear(d + config.noise_dim, TARGET_LAYOUT.width)

    def num_parameters(self) -> int:
        """Trainable parameters (normalisation buffers excluded)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def forward(self, x: torch.Tensor, h: torch.Tensor, goal: torch.Tensor, goal_mask: torch.Tensor | None = None,
                occupancy: torch.Tensor | None = None, occupancy_mask: torch.Tensor | None = None,
                noise: torch.Tensor | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """Normalised prediction ``y [B, 284]`` (TARGET_LAYOUT) of one step.

        x ``[B, 269]``, h ``[B, 37]``: normalised state and history. goal ``[B, 15]``: the 5
        goal joints (m, canonical frame of t); goal_mask ``[B, 5]`` bool, True = part given,
        False = masked (None: all given). occupancy ``[B, 15625]`` bool canonical grid (cell
        ``(i*25+j)*25+k``); occupancy_mask ``[B]`` bool, True = given, False = masked (None: all
        given; occupancy None: all masked).
        noise ``[B, noise_dim]``: drawn from N(0, 1) with ``generator`` (on x's device) if None.
        """
        b = x.shape[0]
        tokens = [self.x_embed(x) + self.type_embed[0], self.h_embed(h) + self.type_embed[1],
                  self._goal_token(goal, goal_mask) + self.type_embed[2]]  # each [B, d]
        tokens = torch.stack(tokens, dim=1)  # [B, 3, d]
        if self.config.use_occupancy:
            occ = self._occupancy_tokens(occupancy, occupancy_mask, b, x) + self.type_embed[3]  # [B, n_occ, d]
            tokens = torch.cat([tokens, occ], dim=1)  # [B, 3 + n_occ, d]
        memory = self.encoder(tokens)  # [B, n, d]
        query = self.query.expand(b, -1, -1)  # [B, 1, d]
        for layer in self.decoder:
            query = layer(query, memory)  # [B, 1, d]
        if noise is None:
            noise = torch.randn((b, self.config.noise_dim), generator=generator, device=x.device, dtype=x.dtype)
        return self.head(torch.cat([query[:, 0], noise], dim=-1))  # [B, 284]

    def predict(self, x: torch.Tensor, h: torch.Tensor, goal: torch.Tensor, goal_mask: torch.Tensor | None = None,
                occupancy: torch.Tensor | None = None, occupancy_mask: torch.Tensor | None = None,
                noise: torch.Tensor | None = None, generator: torch.Generator | None = None,
                frame: torch.Tensor | None = None, volumes: SceneVolumes | None = None,
                volume_index: torch.Tensor | None = None) -> Prediction:
        """:meth:`forward`, then field regulation (config.field_regulation, scene volumes given).

        The field reads the **scene volumes** (the batch's ``volumes`` and ``volume_index [B]``)
        around the step's canonical frame ``frame [B, 4]`` (physical: origin x, y, heading,
        root z), not the canonical grid, coarsened to ``config.field_unit`` (8 cm: a voxel free
        if any of its 4 cm voxels is; made once per batch and kept on ``volumes``). It works in
        physical units (denormalised ``x`` and ``y``) and its correction is added back to the normalised output, so gradients flow
        through it (paper: field regulation is part of training). It runs whether or not the
        network sees occupancy (``use_occupancy=False``); rows with ``occupancy_mask`` False get
        no correction. Without ``volumes`` there is no field (``Prediction.field`` None).
        """
        y_network = self(x, h, goal, goal_mask, occupancy, occupancy_mask, noise, generator)
        if not self.config.field_regulation or volumes is None:
            return Prediction(y_network, y_network, None)
        if frame is None or volume_index is None:
            raise ValueError("field regulation needs frame and volume_index along with volumes")
        norm = self.normalizer
        y_phys = norm.denormalise("y", y_network)
        constants = dataclasses.replace(FIELD, scale=FIELD.scale * self.config.field_strength)
        regulated, field = regulate(y_phys, norm.denormalise("x", x), frame, volumes, volume_index, occupancy_mask,
                                    self.config.field_direction, constants, self.config.field_unit)
        y = y_network + (regulated - y_phys) / norm.y_std  # [B, 284]: only the shifted slices change
        return Prediction(y, y_network, field)

    def _goal_token(self, goal: torch.Tensor, goal_mask: torch.Tensor | None) -> torch.Tensor:
        """``[B, d]``: embedding of the visible goal parts plus one learned vector per masked part."""
        if goal_mask is None:
            return self.goal_embed(goal)
        parts = goal.reshape(-1, GOAL_PARTS, 3)  # [B, 5, 3]
        visible = torch.where(goal_mask[..., None], parts, torch.zeros_like(parts)).reshape(-1, GOAL_WIDTH)  # [B, 15]
        return self.goal_embed(visible) + (~goal_mask).to(goal.dtype) @ self.goal_masked  # [B, d]

    def _occupancy_tokens(self, occupancy: torch.Tensor | None, occupancy_mask: torch.Tensor | None, b: int,
                          like: torch.Tensor) -> torch.Tensor:
        """``[B, n_occ, d]`` occupancy tokens; masked (or absent) rows become the learned token."""
        n = self.config.occupancy_tokens
        absent = self.no_occupancy.expand(b, n, -1)  # [B, n, d]
        if self.patch_embed is not None:
            absent = absent + self.patch_embed
        if occupancy is None:
            return absent
        if self.patch_embed is None:
            seen = self._embed_cells(occupancy, like)[:, None]  # [B, 1, d]
        else:
            cells = occupancy.to(like.dtype)  # [B, 15625] 0/1
            p, m = CELLS // PATCH, PATCH
            cells = cells.reshape(b, p, m, p, m, p, m)  # [B, pi, ci, pj, cj, pk, ck]
            cells = cells.permute(0, 1, 3, 5, 2, 4, 6).reshape(b, p**3, m**3)  # [B, 125 patches, 125 cells]
            seen = self.occupancy_embed(cells) + self.patch_embed  # [B, 125, d]
        if occupancy_mask is None:
            return seen
        return torch.where(occupancy_mask[:, None, None], seen, absent)  # [B, n, d]

    def _embed_cells(self, occupancy: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """``[B, d]``: the one-token occupancy embedding ``W cells + b`` of ``occupancy [B, 15625]`` bool.

        Training (gradients on), GPUs and large batches take the dense product. Small inference
        batches on CPU (at most :data:`SPARSE_EMBED_ROWS` rows, ``d >= SPARSE_EMBED_WIDTH``) sum
        the weight columns of each row's solid cells, or subtract those of its free cells from
        the sum of all columns when most are solid: the same product up to float rounding,
        reading a fraction of the 15,625 x d weights that a small dense product streams through
        memory (paper config, 1 thread, 12 % solid: 2.3 ms against 4.3 at batch 1, even at 16,
        dense ahead from there and for narrow models).
        """
        layer = self.occupancy_embed
        if (torch.is_grad_enabled() or occupancy.device.type != "cpu" or occupancy.dtype != torch.bool
                or occupancy.shape[0] > SPARSE_EMBED_ROWS or self.config.d_model < SPARSE_EMBED_WIDTH
                or not isinstance(layer, nn.Linear)):  # an int8 layer (hoi_controller.quantize) has no float columns
            return layer(occupancy.to(like.dtype))
        columns = self._weight_columns()  # [15625, d] contiguous, and their sum [d]
        flip = occupancy.sum(dim=1) * 2 > occupancy.shape[1]  # [B] mostly solid: sum the free cells
        chosen = occupancy ^ flip[:, None]
        rows, cells = chosen.nonzero(as_tuple=True)
        offsets = torch.searchsorted(rows, torch.arange(occupancy.shape[0], device=rows.device))
        picked = torch.nn.functional.embedding_bag(cells, columns[0], offsets, mode="sum")  # [B, d]
        summed = torch.where(flip[:, None], columns[1] - picked, picked)
        return (summed + layer.bias).to(like.dtype)

    def _weight_columns(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The occupancy embedding's weight as contiguous columns ``[15625, d]`` and their sum ``[d]``,
        kept until the weight changes: an optimizer step, ``load_state_dict`` or any in-place op on
        the parameter bumps its version; a write through ``weight.data`` does not, so code that
        writes there must also drop ``_columns_cache``."""
        weight = self.occupancy_embed.weight
        key = (weight.data_ptr(), weight._version, weight.device, weight.dtype)
        cached = getattr(self, "_columns_cache", None)
        if cached is None or cached[0] != key:
            columns = weight.detach().t().contiguous()
            cached = self._columns_cache = (key, (columns, columns.sum(dim=0)))
        return cached[1]
