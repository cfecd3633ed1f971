"""BEV decoder: x2 up-blocks from a coarse BEV feature to the output grid, optionally with skips.

CVT's block: bilinear x2, 3x3 conv, BN, ReLU, 1x1 conv, BN, plus a 1x1-projected residual of
the upsampled input. TVB's decoder is a U-Net over the prior net: it starts at the prior's
coarsest block and concatenates the prior's finer block outputs on the way up (skips), then
continues without skips to the BEV grid; the CVT baseline uses the same blocks without skips.

Before the up-blocks, optional context blocks (dilated residual bottlenecks) widen what each
cell of the coarse feature sees: roads and lane lines run across the whole grid, and one
cross-view layer with a 3x3 block sees only a few query cells around each.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class UpBlock(nn.Module):
    """Upsample x2, concatenate an optional skip feature, conv to `out_channels`."""

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int) -> None:
        super().__init__()
        cat = in_channels + skip_channels
        self.conv = nn.Sequential(
            nn.Conv2d(cat, out_channels, 3, 1, 1, bias=False), nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels))
        self.shortcut = nn.Conv2d(cat, out_channels, 1, bias=False)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        """(B, Cin, h, w) [+ skip (B, Cskip, 2h, 2w)] -> (B, Cout, 2h, 2w)."""
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        if skip is not None:
            x = torch.cat([x, skip], dim=1)
        return torch.relu(self.conv(x) + self.shortcut(x))


class ContextBlock(nn.Module):
    """x + a bottleneck (1x1, dilated 3x3, 1x1 at half the channels) whose last BatchNorm starts at
    zero, so a new block is the identity: added to trained weights, it changes nothing at step 0.
    No activation after the sum, so the identity holds for inputs of any sign (fused features)."""

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        mid = max(channels // 2, 1)
        self.body = nn.Sequential(
            nn.Conv2d(channels, mid, 1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, 1, dilation, dilation=dilation, bias=False), nn.BatchNorm2d(mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, channels, 1, bias=False), nn.BatchNorm2d(channels))
        nn.init.zeros_(self.body[-1].weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) -> (B, C, h, w)."""
        return x + self.body(x)


class BevDecoder(nn.Module):
    """Context blocks (one per entry of `context_dilations`) at the input's resolution, then a chain
    of UpBlocks; the first len(skip_channels) blocks take a skip feature each."""

    def __init__(self, in_channels: int, skip_channels: Sequence[int], out_channels: Sequence[int],
                 context_dilations: Sequence[int] = ()) -> None:
        super().__init__()
        self.context = nn.Sequential(*(ContextBlock(in_channels, d) for d in context_dilations))
        skips = list(skip_channels) + [0] * (len(out_channels) - len(skip_channels))
        blocks, prev = [], in_channels
        for skip, width in zip(skips, out_channels):
            blocks.append(UpBlock(prev, skip, width))
            prev = width
        self.blocks = nn.ModuleList(blocks)
        self.out_channels = prev

    def forward(self, x: torch.Tensor, skips: Sequence[torch.Tensor] = ()) -> torch.Tensor:
        """x (B, Cin, h, w), skips coarse to fine -> (B, out_channels[-1], h * 2^blocks, w * 2^blocks)."""
        x = self.context(x)
        for k, block in enumerate(self.blocks):
            x = block(x, skips[k] if k < len(skips) else None)
        return x
