"""Fusion in the ego frame: warping (warp.py), map-level strategies (strategies.py) and learned
feature-level strategies on warped BEV features (learned.py). `feature_level.FeatureLevelFusion`
(a trained cooperative TVB behind the map-level strategies' interface) is imported from its
module, not from here: it needs coperc.models, which itself imports this package."""

from coperc.fusion.strategies import (
    KNOWN_STRATEGIES,
    AgentFeatures,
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
from coperc.fusion.learned import (
    KNOWN_FEATURE_FUSIONS,
    AttFuse,
    ConvGRUCell,
    DiscoNet,
    FCooper,
    FeatureFusion,
    V2VNet,
    build_feature_fusion,
)
from coperc.fusion.warp import warp, warp_to_ego

__all__ = [
    "KNOWN_FEATURE_FUSIONS",
    "AttFuse",
    "ConvGRUCell",
    "DiscoNet",
    "FCooper",
    "FeatureFusion",
    "V2VNet",
    "build_feature_fusion",
    "KNOWN_STRATEGIES",
    "AgentFeatures",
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
