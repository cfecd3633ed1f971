"""A trained cooperative TVB as a fusion strategy: fuse the agents' BEV features, decode once.

`FeatureLevelFusion` has the map-level strategies' interface (`name`, `fuse(FusionInput) ->
probabilities (3, H, W)`), so `coperc run` and `coperc bench coop` score F-Cooper, AttFuse,
V2VNet and DiscoNet beside ego / mean / max / BAF with the same loop. It reads
`FusionInput.features` (the ego's own first) and ignores the maps.
"""

from __future__ import annotations

import torch

from coperc.fusion.strategies import FusionInput
from coperc.models.coop import CooperativeTVB


class FeatureLevelFusion:
    """`model.fusion_net` over the agents' features, then `model.base.decode` with `samples` candidates."""

    def __init__(self, model: CooperativeTVB, samples: int, name: str | None = None) -> None:
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.model = model.eval()
        self.samples = samples
        self.name = name or model.fusion_name

    @torch.inference_mode()
    def fuse(self, inputs: FusionInput) -> torch.Tensor:
        if not inputs.features:
            raise ValueError(f"strategy {self.name!r} fuses BEV features, but the input holds none "
                             f"(not even the ego's own)")
        features = torch.stack([a.features.float() for a in inputs.features])[None]    # (1, A, C, h, w)
        to_ego = torch.stack([a.to_ego for a in inputs.features])[None]                 # (1, A, 4, 4)
        present = torch.ones(features.shape[:2], dtype=torch.bool)
        fused = self.model.fusion_net(features, present, to_ego, self.model.config.query_grid)
        generator = torch.Generator().manual_seed(inputs.seed)
        out = self.model.base.decode(fused, {}, samples=self.samples, generator=generator, uncertainty=False)
        return torch.sigmoid(out["fused"][0])
