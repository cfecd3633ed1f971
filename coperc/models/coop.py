"""CooperativeTVB: TVB with learned feature-level fusion of several agents' BEV features.

Every present agent's cameras go through the one shared TVB encoder (each agent in its own
vehicle frame), the agents' BEV features x (on `ModelConfig.query_grid`) are fused in the
ego's frame by a `coperc.models.feature_fusion.FeatureFusion` (F-Cooper, AttFuse, V2VNet, DiscoNet),
and the rest of TVB (`TVB.decode`: prior, decoder, candidates, BAF, losses) runs once on the
fused features. Outputs are TVB's, for the ego.

The fusion is not part of ModelConfig: a checkpoint of kind "coop_tvb" names it in
`extra["fusion"] = {"name": ..., "kwargs": {...}}`, which `checkpoint.save` writes from
`fusion_spec()` and `checkpoint.load` reads back (see checkpoint.py).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from coperc.models.feature_fusion import KNOWN_FEATURE_FUSIONS, FeatureFusion, build_feature_fusion
from coperc.models.config import ModelConfig
from coperc.models.tvb import TVB


def check_fusion_spec(spec: Any) -> tuple[str, dict[str, Any]]:
    """(name, kwargs) of a fusion spec: a name or {"name": str, "kwargs": dict}; ValueError when bad."""
    if isinstance(spec, str):
        spec = {"name": spec}
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str) or not spec["name"]:
        raise ValueError(f"a coop_tvb model needs its feature fusion named (one of "
                         f"{', '.join(KNOWN_FEATURE_FUSIONS)}), got {spec!r}")
    name, kwargs = spec["name"], spec.get("kwargs") or {}
    if name not in KNOWN_FEATURE_FUSIONS:
        raise ValueError(f"unknown feature fusion {name!r}; known: {', '.join(KNOWN_FEATURE_FUSIONS)}")
    if not isinstance(kwargs, dict) or not all(isinstance(k, str) for k in kwargs):
        raise ValueError(f"fusion kwargs must be a mapping of names to values, got {kwargs!r}")
    return name, dict(kwargs)


class CooperativeTVB(nn.Module):
    """TVB (`base`) whose encoder features of several agents are fused by `fusion_net` before decoding."""

    kind = "coop_tvb"

    def __init__(self, base: TVB, fusion_net: FeatureFusion, fusion_name: str,
                 fusion_kwargs: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.base, self.fusion_net = base, fusion_net
        self.fusion_name, self.fusion_kwargs = fusion_name, dict(fusion_kwargs or {})

    @property
    def config(self) -> ModelConfig:
        """The ModelConfig of the underlying TVB (the fusion is described by `fusion_spec`)."""
        return self.base.config

    def fusion_spec(self) -> dict[str, Any]:
        """What a checkpoint stores to rebuild the fusion: {"name": str, "kwargs": dict}."""
        return {"name": self.fusion_name, "kwargs": dict(self.fusion_kwargs)}

    @classmethod
    def from_config(cls, cfg: ModelConfig, fusion: str | dict[str, Any] | None = None,
                    **fusion_kwargs: Any) -> CooperativeTVB:
        """A fresh TVB for `cfg` with the feature fusion `fusion` (a name, or a `fusion_spec()` dict)."""
        name, kwargs = check_fusion_spec(fusion)
        kwargs.update(fusion_kwargs)
        return cls(TVB.from_config(cfg), build_feature_fusion(name, cfg.embed_dim, **kwargs), name, kwargs)

    @classmethod
    def from_tvb(cls, tvb: TVB, fusion: str | dict[str, Any], **fusion_kwargs: Any) -> CooperativeTVB:
        """Start from a (trained) single-agent TVB: its weights are copied, `tvb` itself is left alone."""
        if not isinstance(tvb, TVB):
            raise TypeError(f"from_tvb needs a TVB, got {type(tvb).__name__}")
        model = cls.from_config(tvb.config, fusion, **fusion_kwargs)
        model.base.load_state_dict(tvb.state_dict())
        device = next(tvb.parameters()).device
        return model.to(device)

    def encode(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Each present agent's BEV features in its own frame, (B, A, C, h, w); absent slots are 0 and not computed.

        A batch may carry them already as "features" (what this encoder gave for each agent: a
        frozen encoder's output cached by `GroupsInMemory.cache_features`, or received over the
        bus at run time); then no image is needed.
        """
        if "features" in batch:
            return batch["features"]
        images = batch["images"]
        b, a = images.shape[:2]
        present = batch["present"].to(device=images.device, dtype=torch.bool)
        if tuple(present.shape) != (b, a):
            raise ValueError(f"present must be {(b, a)}, got {tuple(present.shape)}")
        grid = self.config.query_grid
        if bool(present.all()):  # no gather/scatter: the common case of full groups
            x = self.base.encoder(images.flatten(0, 1), batch["intrinsics"].flatten(0, 1),
                                  batch["cam_to_ego"].flatten(0, 1))
            return x.reshape(b, a, *x.shape[1:])
        x = self.base.encoder(images[present], batch["intrinsics"][present], batch["cam_to_ego"][present])
        out = x.new_zeros((b, a, x.shape[1], grid.height, grid.width))
        out[present] = x
        return out

    def forward(self, batch: dict[str, torch.Tensor], samples: int | None = None, step: int = 0,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor | dict[str, torch.Tensor]]:
        """TVB's outputs for the ego, from the fused features of every present agent.

        batch: "images" (B, A, Ncam, 3, H, W) in [0, 1], "intrinsics" (B, A, Ncam, 3, 3),
        "cam_to_ego" (B, A, Ncam, 4, 4) (each camera in its own agent's vehicle frame), or instead
        of those three "features" (B, A, C, h, w) (see `encode`); "present"
        (B, A) bool with agent 0 the ego, "agent_to_ego" (B, A, 4, 4); optionally the ego's
        targets "bev" (B, 3, Hb, Wb) and "visibility" (B, Hb, Wb). A single-agent batch
        (images (B, Ncam, 3, H, W), no "present") is taken as the ego alone.
        samples, step, generator and the outputs are TVB.forward's.
        """
        if "present" not in batch and batch["images"].dim() == 5:
            batch = as_ego_alone(batch)
        features = self.encode(batch)
        fused = self.fusion_net(features, batch["present"], batch["agent_to_ego"], self.config.query_grid)
        return self.base.decode(fused, batch, samples, step, generator)


def shares_encoder(model: CooperativeTVB, tvb: TVB) -> bool:
    """Whether `model`'s encoder is `tvb`'s (same weights): then it can fuse the BEV features
    that vehicles running `tvb` send."""
    mine, theirs = model.base.encoder.state_dict(), tvb.encoder.state_dict()
    return mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)


def as_ego_alone(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A single-agent batch (the tensors of docs/conventions.md) as a group of one: an A = 1 axis, present, identity transform."""
    images = batch["images"]
    b = images.shape[0]
    out = dict(batch)
    for key in ("images", "intrinsics", "cam_to_ego"):
        out[key] = batch[key][:, None]
    out["present"] = torch.ones((b, 1), dtype=torch.bool, device=images.device)
    out["agent_to_ego"] = torch.eye(4, dtype=batch["cam_to_ego"].dtype, device=images.device).expand(b, 1, 4, 4)
    return out
