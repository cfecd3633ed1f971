"""Feature-level (intermediate) fusion of BEV features: the learned baselines of OPV2V's table.

One interface for every strategy:

    forward(features (B, A, C, h, w), present (B, A) bool, agent_to_ego (B, A, 4, 4), grid) -> (B, C, h, w)

Agent 0 is the ego; `present` masks padded or absent agents; each agent's features are on its
own copy of `grid` (typically `ModelConfig.query_grid`, where TVB's BEV feature x lives) and
`agent_to_ego` is the per-agent transform of docs/conventions.md. `FeatureFusion.forward` warps every agent
into the ego frame with `coperc.warp.warp` (the code used at run time) and hands the
strategy's `combine` the warped features and mask = present & valid-after-warp.

Masking contract, kept by every strategy: a masked (agent, cell) never contributes, neither as
zero nor as its contents (which are zeroed before `combine`, so NaN padding cannot leak through
0 * NaN). The ego's transform is the identity, so it is valid everywhere and every cell has a
contributor; a cell with none (only if the ego's transform is not the identity) carries no
agent's features (FCooper and DiscoNet give 0 there).
Convolutions treat an agent's view boundary like a map edge (zeros beyond), as
BAF's masked path does (coperc.models.baf).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np
import torch
from torch import nn

from coperc.geometry import BevGrid
from coperc.warp import warp


def _masked_softmax(scores: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Softmax over `dim` among the entries where mask is True; masked weights are exactly 0.

    Masked scores are set to the dtype's lowest finite value rather than -inf, so a slice with
    no valid entry gives all-zero weights (and zero gradients) instead of NaN.
    """
    filled = scores.masked_fill(~mask, torch.finfo(scores.dtype).min)
    return filled.softmax(dim=dim) * mask.to(scores.dtype)


class FeatureFusion(nn.Module, ABC):
    """Base class: warp agents' features into the ego frame, then `combine` them (see the module docstring)."""

    name: str

    def forward(
        self, features: torch.Tensor, present: torch.Tensor, agent_to_ego: np.ndarray | torch.Tensor, grid: BevGrid
    ) -> torch.Tensor:
        """Fuse features (B, A, C, h, w), each in its agent's frame, into the ego's (B, C, h, w)."""
        if features.dim() != 5:
            raise ValueError(f"features must be (B, A, C, h, w), got {tuple(features.shape)}")
        batch = tuple(features.shape[:2])
        if tuple(present.shape) != batch:
            raise ValueError(f"present must be {batch}, got {tuple(present.shape)}")
        present = present.to(device=features.device, dtype=torch.bool)
        if not bool(present[:, 0].all()):
            raise ValueError("agent 0 is the ego and must be present in every sample")
        warped, valid = warp(features, agent_to_ego, grid)            # valid (B, A, h, w)
        mask = present[:, :, None, None] & valid
        warped = torch.where(mask[:, :, None], warped, 0.0)           # no padding value reaches combine
        return self.combine(warped, mask)

    @abstractmethod
    def combine(self, warped: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """warped (B, A, C, h, w) in the ego frame, zero where masked; mask (B, A, h, w) bool -> fused (B, C, h, w)."""


class FCooper(FeatureFusion):
    """F-Cooper (Chen et al. 2019), maxout fusion: per-cell, per-channel max over the valid agents.

    Parameter-free; an ego alone returns its own features exactly.
    """

    name = "fcooper"

    def combine(self, warped: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        fused = torch.where(mask[:, :, None], warped, -torch.inf).amax(dim=1)
        return torch.where(mask.any(dim=1)[:, None], fused, 0.0)


class AttFuse(FeatureFusion):
    """OPV2V's AttFuse (Xu et al. 2022): per-cell multi-head self-attention across agents, ego slot kept.

    At every cell the agents' feature vectors are the tokens. Only the ego's output token is
    kept, so only the ego's query is computed; keys and values come from the agents valid at
    the cell. Learned 1x1 projections (query, key, value, output) replace OPV2V's
    projection-free dot product, giving `heads` independent attention patterns. An ego alone
    attends only to itself (weight 1): the output is `out(value(x_ego))`, the value path, which
    starts as the identity, so an untrained AttFuse hands a single-agent decoder its own
    features and the fusion is learned from there.
    """

    name = "attfuse"

    def __init__(self, channels: int, heads: int = 4) -> None:
        super().__init__()
        if channels < 1 or heads < 1 or channels % heads:
            raise ValueError(f"heads ({heads}) must divide channels ({channels})")
        self.heads = heads
        self.query = nn.Conv2d(channels, channels, 1)
        self.key = nn.Conv2d(channels, channels, 1)
        self.value = nn.Conv2d(channels, channels, 1)
        self.out = nn.Conv2d(channels, channels, 1)
        for conv in (self.value, self.out):
            nn.init.dirac_(conv.weight)
            nn.init.zeros_(conv.bias)

    def combine(self, warped: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, a, c, h, w = warped.shape
        d = c // self.heads
        flat = warped.reshape(b * a, c, h, w)
        q = self.query(warped[:, 0]).reshape(b, 1, self.heads, d, h, w)
        k = self.key(flat).reshape(b, a, self.heads, d, h, w)
        v = self.value(flat).reshape(b, a, self.heads, d, h, w)
        scores = (q * k).sum(dim=3) / math.sqrt(d)                              # (B, A, heads, h, w)
        weights = _masked_softmax(scores, mask[:, :, None], dim=1)
        context = (weights[:, :, :, None] * v).sum(dim=1).reshape(b, c, h, w)
        return self.out(context)


class ConvGRUCell(nn.Module):
    """Convolutional GRU cell (Ballas et al. 2016): h' = (1 - z) h + z tanh(W [x, r h])."""

    def __init__(self, channels: int, kernel: int = 3) -> None:
        super().__init__()
        self.gates = nn.Conv2d(2 * channels, 2 * channels, kernel, padding=kernel // 2)
        self.candidate = nn.Conv2d(2 * channels, channels, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """x, h (N, C, H, W) -> the updated state (N, C, H, W)."""
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], dim=1))).chunk(2, dim=1)
        candidate = torch.tanh(self.candidate(torch.cat([x, r * h], dim=1)))
        return (1.0 - z) * h + z * candidate


class V2VNet(FeatureFusion):
    """V2VNet (Wang et al. 2020): `rounds` of neighbour message passing with a ConvGRU update; the ego's final state.

    Every agent's state starts as its warped features. Each round, the message from neighbour
    j to agent i is relu(3x3 conv on [h_j, h_i]) (V2VNet as OpenCOOD implements it: the sender's state
    with the receiver's); agent i takes the per-cell mean over the neighbours j != i valid at
    the cell (0 where none is) and updates its state with a shared ConvGRU cell. States stay
    zero where their agent is masked, so a blind area never becomes a message. Everything is
    already in the ego frame, so messages combine cell-wise (no per-round re-warping; the
    paper's pose-noise handling is not modelled). An ego alone receives only zero messages:
    the output is `rounds` GRU updates of its features with a zero input. The update gate starts
    mostly shut (bias -2, z about 0.12), so an untrained V2VNet stays close to the ego's own
    features and training opens it where messages help.
    """

    name = "v2vnet"

    def __init__(self, channels: int, rounds: int = 3, kernel: int = 3) -> None:
        super().__init__()
        if rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {rounds}")
        self.rounds = rounds
        # conv([h_j, h_i]) = conv_j(h_j) + conv_i(h_i): one conv per agent, not one per pair.
        self.message_sender = nn.Conv2d(channels, channels, kernel, padding=kernel // 2)
        self.message_receiver = nn.Conv2d(channels, channels, kernel, padding=kernel // 2, bias=False)
        self.gru = ConvGRUCell(channels, kernel)
        with torch.no_grad():
            self.gru.gates.bias[:channels].fill_(-2.0)   # the update gate z: first half of the gates

    def combine(self, warped: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, a, c, h, w = warped.shape
        others = ~torch.eye(a, dtype=torch.bool, device=mask.device)[None, :, :, None, None]
        pairs = mask[:, :, None] & mask[:, None, :] & others                     # (B, A_i, A_j, h, w)
        pairs = pairs.to(warped.dtype)
        weights = pairs / pairs.sum(dim=2, keepdim=True).clamp_min(1.0)           # mean over valid neighbours
        keep = mask[:, :, None]
        state = warped
        for _ in range(self.rounds):
            flat = state.reshape(b * a, c, h, w)
            sender = self.message_sender(flat).reshape(b, a, c, h, w)
            receiver = self.message_receiver(flat).reshape(b, a, c, h, w)
            messages = torch.relu(sender[:, None] + receiver[:, :, None])         # (B, A_i, A_j, C, h, w)
            received = (weights[:, :, :, None] * messages).sum(dim=2)             # (B, A, C, h, w)
            updated = self.gru(received.reshape(b * a, c, h, w), flat).reshape(b, a, c, h, w)
            state = torch.where(keep, updated, 0.0)
        return state[:, 0]


class DiscoNet(FeatureFusion):
    """DiscoNet's fusion (Li et al. 2021): per-cell edge weights softmaxed across agents, weighted sum.

    A 1x1-conv edge encoder on [ego, agent] features scores each agent at each cell (the ego
    paired with itself); the weights are a softmax over the agents valid at the cell, and the
    output is the weighted sum of their warped features. An ego alone gets weight 1: its own
    features exactly. DiscoNet's knowledge distillation from an early-fusion teacher (a
    training-time loss) is not implemented here; this is its student-side fusion only.
    """

    name = "disconet"

    def __init__(self, channels: int, hidden: int | None = None) -> None:
        super().__init__()
        hidden = hidden or max(channels // 2, 8)
        self.edge = nn.Sequential(
            nn.Conv2d(2 * channels, hidden, 1), nn.ReLU(), nn.Conv2d(hidden, 1, 1),
        )

    def combine(self, warped: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, a, c, h, w = warped.shape
        pairs = torch.cat([warped[:, :1].expand(-1, a, -1, -1, -1), warped], dim=2)   # (B, A, 2C, h, w)
        scores = self.edge(pairs.reshape(b * a, 2 * c, h, w)).reshape(b, a, h, w)
        weights = _masked_softmax(scores, mask, dim=1)
        return (weights[:, :, None] * warped).sum(dim=1)


KNOWN_FEATURE_FUSIONS = ("fcooper", "attfuse", "v2vnet", "disconet")


def build_feature_fusion(name: str, channels: int, **kw: object) -> FeatureFusion:
    """The feature-level fusion `name` for `channels`-channel BEV features; kw go to its constructor."""
    if name == "fcooper":
        return FCooper(**kw)  # parameter-free: channels is not needed
    elif name == "attfuse":
        return AttFuse(channels, **kw)
    elif name == "v2vnet":
        return V2VNet(channels, **kw)
    elif name == "disconet":
        return DiscoNet(channels, **kw)
    raise ValueError(f"unknown feature fusion {name!r}; known: {', '.join(KNOWN_FEATURE_FUSIONS)}")
