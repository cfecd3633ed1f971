"""Map-level fusion strategies behind one interface: `fuse(FusionInput) -> probabilities (3, H, W)`.

Every input is already in the ego's frame (see coperc.warp). Each received agent comes
with a valid mask: a cell outside its view is unknown and never counts, neither as zero nor as
background. The ego is valid everywhere, so every cell has at least one contributor.

The ego's own map for the map-level strategies (ego, mean, max, attention) is `ego_fused` (its
TVB + BAF output) when given, else the mean of its candidates; so with no peers every strategy
returns exactly what `EgoOnly` returns. A peer's map is the mean of what it sent (its
candidates, or its single confidence map).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from coperc.geometry import BevGrid
from coperc.models.baf import BevAttentionFusion
from coperc.models.config import NUM_CLASSES
from coperc.warp import warp_to_ego


def _as_mask(valid: torch.Tensor) -> torch.Tensor:
    valid = torch.as_tensor(valid)
    return valid > 0.5 if valid.is_floating_point() else valid.to(torch.bool)


@dataclass
class AgentMaps:
    """One received agent, warped into the ego frame.

    probs: candidates (N_a, 3, H, W) or a confidence map (1, 3, H, W) (a (3, H, W) map is
    taken as (1, 3, H, W)); valid: (H, W) mask of ego cells inside the agent's view (float
    masks are thresholded at 0.5).
    """

    probs: torch.Tensor
    valid: torch.Tensor

    def __post_init__(self) -> None:
        if self.probs.dim() == 3:
            self.probs = self.probs[None]
        self.valid = _as_mask(self.valid).to(self.probs.device)
        if self.probs.dim() != 4 or self.probs.shape[1] != NUM_CLASSES or self.probs.shape[0] < 1:
            raise ValueError(f"agent probs must be (N_a, {NUM_CLASSES}, H, W), got {tuple(self.probs.shape)}")
        if tuple(self.valid.shape) != tuple(self.probs.shape[-2:]):
            raise ValueError(f"agent valid mask must be {tuple(self.probs.shape[-2:])}, got {tuple(self.valid.shape)}")

    @classmethod
    def from_message(
        cls,
        probs: torch.Tensor,
        sender_pose: np.ndarray | torch.Tensor,
        ego_pose: np.ndarray | torch.Tensor,
        grid: BevGrid,
        *,
        mode: str = "bilinear",
    ) -> AgentMaps:
        """Warp a received map (N_a, 3, H, W) or (3, H, W), with the sender's pose at capture, into the ego frame."""
        warped, valid = warp_to_ego(probs, sender_pose, ego_pose, grid, mode=mode)
        return cls(warped, valid)


@dataclass
class AgentFeatures:
    """One agent's BEV features (C, h, w) in its own vehicle frame (on the model's query grid),
    with its vehicle-to-ego transform (4, 4): what feature-level strategies fuse. They warp
    the features themselves (`coperc.models.feature_fusion.FeatureFusion`)."""

    features: torch.Tensor
    to_ego: torch.Tensor

    def __post_init__(self) -> None:
        self.to_ego = torch.as_tensor(self.to_ego, dtype=torch.float32)
        if self.features.dim() != 3 or tuple(self.to_ego.shape) != (4, 4):
            raise ValueError(f"agent features must be (C, h, w) with a (4, 4) transform, got "
                             f"{tuple(self.features.shape)} and {tuple(self.to_ego.shape)}")


@dataclass
class FusionInput:
    """What the ego fuses: its own candidates (N, 3, H, W), the received agents, and optionally
    `ego_fused` (3, H, W), the ego's own TVB + BAF probabilities.

    For feature-level strategies: `features`, the BEV features of the ego (first, identity
    transform) and of every peer whose features arrived; `seed` seeds the latent draws of a
    strategy that decodes them, so that a rerun gives the same maps. Map-level strategies read
    the maps, feature-level ones the features; a run fills in what its strategies need.
    """

    ego: torch.Tensor
    agents: Sequence[AgentMaps] = field(default_factory=tuple)
    ego_fused: torch.Tensor | None = None
    features: Sequence[AgentFeatures] = field(default_factory=tuple)
    seed: int = 0

    def __post_init__(self) -> None:
        self.agents = tuple(self.agents)
        self.features = tuple(self.features)
        if self.ego.dim() != 4 or self.ego.shape[1] != NUM_CLASSES or self.ego.shape[0] < 1:
            raise ValueError(f"ego candidates must be (N, {NUM_CLASSES}, H, W), got {tuple(self.ego.shape)}")
        size = tuple(self.ego.shape[-2:])
        if self.ego_fused is not None and tuple(self.ego_fused.shape) != (NUM_CLASSES,) + size:
            raise ValueError(f"ego_fused must be {(NUM_CLASSES,) + size}, got {tuple(self.ego_fused.shape)}")
        for k, agent in enumerate(self.agents):
            if tuple(agent.probs.shape[-2:]) != size:
                raise ValueError(f"agent {k} maps are {tuple(agent.probs.shape[-2:])}, the ego's {size}")

    def ego_map(self) -> torch.Tensor:
        """The ego's own best map (3, H, W): `ego_fused` if given, else the mean of its candidates."""
        return self.ego_fused if self.ego_fused is not None else self.ego.mean(dim=0)

    def stacked(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-agent maps (1 + A, 3, H, W), ego first, and their valid masks (1 + A, H, W)."""
        ego = self.ego_map()
        maps = [ego] + [a.probs.mean(dim=0) for a in self.agents]
        valid = [torch.ones(ego.shape[-2:], dtype=torch.bool, device=ego.device)] + [a.valid for a in self.agents]
        return torch.stack(maps), torch.stack(valid)


@runtime_checkable
class FusionStrategy(Protocol):
    """The one fusion interface: a name for reports and `fuse` -> fused probabilities (3, H, W)."""

    name: str

    def fuse(self, inputs: FusionInput) -> torch.Tensor: ...


class EgoOnly:
    """No cooperation (the 'No fusion' / CVT row of CoBEVT's and the paper's tables): the ego's own map."""

    name = "ego"

    def fuse(self, inputs: FusionInput) -> torch.Tensor:
        return inputs.ego_map().clone()


class MeanFusion:
    """Late fusion by averaging (CoBEVT's 'Map fusion' style): per-cell mean of the agents valid there."""

    name = "mean"

    def fuse(self, inputs: FusionInput) -> torch.Tensor:
        maps, valid = inputs.stacked()
        total = torch.where(valid[:, None], maps, 0.0).sum(dim=0)
        return total / valid.sum(dim=0).to(maps.dtype)  # the ego counts everywhere: never zero


class MaxFusion:
    """F-Cooper's element-wise max-out (Chen et al. 2019), applied to probability maps: per-cell max over valid agents."""

    name = "max"

    def fuse(self, inputs: FusionInput) -> torch.Tensor:
        maps, valid = inputs.stacked()
        return torch.where(valid[:, None], maps, -torch.inf).amax(dim=0)


class AttentionFusion:
    """Per-cell attention across agents without learned weights (a parameter-free AttFuse/DiscoNet-style baseline).

    score = sum over classes of |p - 0.5| (confidence) / temperature; softmax over the agents
    valid at the cell; the fused map is the score-weighted sum of the agents' maps.
    """

    name = "attention"

    def __init__(self, temperature: float = 0.1) -> None:
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        self.temperature = float(temperature)

    def fuse(self, inputs: FusionInput) -> torch.Tensor:
        maps, valid = inputs.stacked()
        score = (maps - 0.5).abs().sum(dim=1) / self.temperature                # (1 + A, H, W)
        weights = torch.where(valid, score, -torch.inf).softmax(dim=0)        # exactly 0 where invalid
        return (weights[:, None] * torch.where(valid[:, None], maps, 0.0)).sum(dim=0)


class CooperativeBAF:
    """The paper's BAF (Eq. 11-13) across vehicles: every agent's warped candidates form one candidate set.

    The module is typically the ego TVB's trained `model.fusion`. An agent's candidates count
    only inside its valid mask (`BevAttentionFusion.forward` with `valid`). Each candidate is weighted on its own,
    so the ego contributes in the same currency as its peers: its N candidates when every peer
    sent candidates, its own fused map when some peer sent a single confidence map (otherwise N
    ego candidates would outvote each peer's one map N to 1).
    """

    name = "baf"

    def __init__(self, module: BevAttentionFusion) -> None:
        self.module = module

    def fuse(self, inputs: FusionInput) -> torch.Tensor:
        single_maps = any(a.probs.shape[0] == 1 for a in inputs.agents)
        ego = inputs.ego_map()[None] if single_maps else inputs.ego
        probs = torch.cat([ego] + [a.probs.to(ego.dtype) for a in inputs.agents], dim=0)
        ego_valid = torch.ones((ego.shape[0],) + tuple(ego.shape[-2:]), dtype=torch.bool, device=ego.device)
        valid = torch.cat([ego_valid] + [a.valid.expand(a.probs.shape[0], -1, -1) for a in inputs.agents], dim=0)
        return torch.sigmoid(self.module(probs[None], valid[None])[0])


KNOWN_STRATEGIES = ("ego", "mean", "max", "baf", "attention")


def build_strategies(
    names: Sequence[str], baf_module: BevAttentionFusion | None = None, *, attention_temperature: float = 0.1
) -> list[FusionStrategy]:
    """Strategies for `names`, in that order. 'baf' needs `baf_module` (typically the ego TVB's `model.fusion`)."""
    if isinstance(names, str):
        raise ValueError(f"names must be a sequence of strategy names, got the string {names!r}")
    out: list[FusionStrategy] = []
    for name in names:
        if name == "ego":
            out.append(EgoOnly())
        elif name == "mean":
            out.append(MeanFusion())
        elif name == "max":
            out.append(MaxFusion())
        elif name == "baf":
            if baf_module is None:
                raise ValueError("fusion strategy 'baf' needs a BevAttentionFusion module (the ego TVB's model.fusion)")
            out.append(CooperativeBAF(baf_module))
        elif name == "attention":
            out.append(AttentionFusion(attention_temperature))
        else:
            raise ValueError(f"unknown fusion strategy {name!r}; known: {', '.join(KNOWN_STRATEGIES)}")
    return out
