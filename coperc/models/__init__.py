"""TVB ("Variational Inference for Bird's Eye View Segmentation") and the deterministic CVT baseline.

    from coperc.models import PRESETS, build_model
    model = build_model("tvb", PRESETS["tvb"])
    out = model(batch)            # out["candidates"] (B, N, 3, H, W), out["fused"], out["uncertainty"]
"""

from coperc.models.checkpoint import Checkpoint, CheckpointError, build_model, load, save
from coperc.models.config import PRESETS, ModelConfig
from coperc.models.coop import CooperativeTVB
from coperc.models.cvt import CVT
from coperc.models.tvb import TVB

__all__ = ["CVT", "PRESETS", "TVB", "Checkpoint", "CheckpointError", "CooperativeTVB", "ModelConfig", "build_model",
           "load", "save"]
