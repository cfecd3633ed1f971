"""Image-space supervision of the encoder's camera features: per-pixel depth and class.

The simulator knows what every pixel shows and how far away it is (`coperc dataset
--aux-labels`); BEVDepth's ablations find explicit depth supervision of the image branch the
largest single gain. This head reads the feature map the cross-view layer attends to (the neck's
merged stride-4 map with the geometric prior) and predicts, per feature cell, log-depth and one
of `coperc.sim.render.PIXEL_CLASSES`. It only adds loss terms: inference never runs it, and with
both weights 0 (the default, the paper's plain recipe) it is not built.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

PIXEL_CLASS_COUNT = 5   # other, road, lane, vehicle, building (coperc.sim.render.PIXEL_CLASSES)
MAX_DEPTH_M = 65.5      # depth PNGs saturate here (uint16 millimetres)


class ImageHead(nn.Module):
    """1x1 convs from camera features (B*Ncam, C, h, w) to log-depth (1) and class logits (5)."""

    def __init__(self, channels: int, stride: int, hidden: int = 32) -> None:
        super().__init__()
        self.stride = stride
        self.net = nn.Sequential(nn.Conv2d(channels, hidden, 1), nn.ReLU(), nn.Conv2d(hidden, 1 + PIXEL_CLASS_COUNT, 1))

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (log-depth (B*Ncam, h, w) in log-metres, class logits (B*Ncam, 5, h, w))."""
        out = self.net(features)
        return out[:, 0], out[:, 1:]

    def losses(self, features: torch.Tensor, depth: torch.Tensor, labels: torch.Tensor) -> dict[str, torch.Tensor]:
        """L1 on log-depth where a surface is in range, cross-entropy on the class.

        depth (B, Ncam, H, W) metres (0: nothing in range), labels (B, Ncam, H, W) long, full image
        resolution; each feature cell is compared with the pixel at its centre.
        """
        log_depth, logits = self(features)
        s, (h, w) = self.stride, log_depth.shape[-2:]
        at = (slice(None), slice(s // 2, s // 2 + s * h, s), slice(s // 2, s // 2 + s * w, s))
        depth_t, labels_t = depth.flatten(0, 1)[at], labels.flatten(0, 1)[at]
        seen = (depth_t > 0) & (depth_t < MAX_DEPTH_M)
        depth_loss = ((log_depth - depth_t.clamp_min(1e-3).log()).abs() * seen).sum() / seen.sum().clamp_min(1)
        return {"image_depth": depth_loss, "image_class": F.cross_entropy(logits, labels_t)}
