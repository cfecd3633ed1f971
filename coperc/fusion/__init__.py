"""The fusion strategies the ego runs, behind one interface (`FusionStrategy.fuse`).

Map-level strategies (strategies.py) fuse confidence maps or candidates already warped into the
ego frame; `FeatureLevelFusion` (feature_level.py) runs a trained cooperative TVB, whose learned
intermediate fusion is a model part (coperc.models.feature_fusion), behind the same interface.
"""

from coperc.fusion.feature_level import FeatureLevelFusion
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
)

__all__ = [
    "KNOWN_STRATEGIES",
    "AgentFeatures",
    "AgentMaps",
    "AttentionFusion",
    "CooperativeBAF",
    "EgoOnly",
    "FeatureLevelFusion",
    "FusionInput",
    "FusionStrategy",
    "MaxFusion",
    "MeanFusion",
    "build_strategies",
]
