"""Fusion in the ego frame: warping received maps (warp.py) and map-level fusion strategies (strategies.py)."""

from coperc.fusion.strategies import (
    KNOWN_STRATEGIES,
    AgentMaps,
    AttentionFusion,
    CooperativeBAF,
    EgoOnly,
    FusionInput,
    FusionStrategy,
    MaxFusion,
    MeanFusion,
    build_strategies,
    masked_baf_logits,
)
from coperc.fusion.warp import warp, warp_to_ego

__all__ = [
    "KNOWN_STRATEGIES",
    "AgentMaps",
    "AttentionFusion",
    "CooperativeBAF",
    "EgoOnly",
    "FusionInput",
    "FusionStrategy",
    "MaxFusion",
    "MeanFusion",
    "build_strategies",
    "masked_baf_logits",
    "warp",
    "warp_to_ego",
]
