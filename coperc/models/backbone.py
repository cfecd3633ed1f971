"""A basic-block ResNet written by hand (torchvision does not import beside this torch wheel).

Stem (3x3 conv, stride 2) then four stages at strides 4, 8, 16, 32; each stage's first block
halves the resolution. `blocks=(1, 1, 1, 1)` is the small CPU backbone, `(3, 4, 6, 3)` with
widths (64, 128, 256, 512) is ResNet-34's layout. Every stage's output is returned; the encoder
attends to the ones its config names.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from coperc.models.config import BACKBONE_STRIDES


class BasicBlock(nn.Module):
    """Two 3x3 convs with BatchNorm and a residual connection (1x1 projection when the shape changes)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                                          nn.BatchNorm2d(out_channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, Cin, H, W) -> (B, Cout, H / stride, W / stride)."""
        y = torch.relu(self.bn1(self.conv1(x)))
        return torch.relu(self.bn2(self.conv2(y)) + self.shortcut(x))


class ResNetBackbone(nn.Module):
    """Image features at strides 4, 8, 16 and 32."""

    strides = BACKBONE_STRIDES

    def __init__(self, widths: Sequence[int], blocks: Sequence[int]) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, widths[0], 3, 2, 1, bias=False),
                                  nn.BatchNorm2d(widths[0]), nn.ReLU(inplace=True))
        stages, prev = [], widths[0]
        for width, count in zip(widths, blocks):
            stages.append(nn.Sequential(BasicBlock(prev, width, stride=2),
                                        *[BasicBlock(width, width) for _ in range(count - 1)]))
            prev = width
        self.stages = nn.ModuleList(stages)
        self.channels = dict(zip(self.strides, widths))

    def forward(self, images: torch.Tensor) -> dict[int, torch.Tensor]:
        """(B, 3, H, W) in [0, 1] -> {stride: (B, C_stride, H / stride, W / stride)} for strides 4, 8, 16, 32."""
        x = self.stem(images * 2.0 - 1.0)  # centre the pixels; the stem's BatchNorm handles scale
        out = {}
        for stride, stage in zip(self.strides, self.stages):
            x = stage(x)
            out[stride] = x
        return out


class FeatureMerge(nn.Module):
    """A small neck: backbone scales projected to `channels` (1x1 conv), upsampled to the finest and summed.

    Gives one map with the finest scale's resolution and the coarser scales' context, so a single
    cross-view layer can attend to it (the geometric encoder: one sampling pass instead of one per scale).
    """

    def __init__(self, in_channels: dict[int, int], strides: Sequence[int], channels: int) -> None:
        super().__init__()
        self.strides = tuple(sorted(strides))
        self.proj = nn.ModuleList(nn.Sequential(nn.Conv2d(in_channels[s], channels, 1, bias=False),
                                                nn.BatchNorm2d(channels)) for s in self.strides)
        self.out = nn.Sequential(nn.ReLU(), nn.Conv2d(channels, channels, 3, 1, 1, bias=False),
                                 nn.BatchNorm2d(channels), nn.ReLU())

    def forward(self, features: dict[int, torch.Tensor]) -> dict[int, torch.Tensor]:
        """{stride: map} -> {finest stride: merged (B, channels, H / finest, W / finest)}."""
        finest = features[self.strides[0]]
        total = self.proj[0](finest)
        for stride, proj in zip(self.strides[1:], self.proj[1:]):
            total = total + F.interpolate(proj(features[stride]), size=finest.shape[-2:], mode="bilinear",
                                          align_corners=False)
        return {self.strides[0]: self.out(total)}
