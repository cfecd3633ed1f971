"""Output heads: the latent-injection head of TVB ("fcomb") and the CVT baseline's plain head."""

from __future__ import annotations

import torch
from torch import nn

from coperc.models.config import NUM_CLASSES


def pointwise(layer: nn.Linear, h: torch.Tensor) -> torch.Tensor:
    """A 1x1 conv on channel-first maps (..., Cin, P) -> (..., Cout, P), written as a matmul.

    With a few channels and many maps this is far faster on CPU than conv2d's kernels.
    """
    return torch.matmul(layer.weight, h) + layer.bias[:, None]


class LatentHead(nn.Module):
    """Tile z over H x W, concatenate it to the decoder features, 1x1 convs to class logits.

    The first 1x1 conv over [features, tiled z] is split into its feature half (run once per
    frame) and its latent half (on constant channels a 1x1 conv is a per-sample bias, a linear
    map of z). That is the same function as the concatenation, but per sample only an add, a ReLU
    and `layers` + 1 small 1x1 convs run, batched over all N samples at once.
    """

    chunk = 1024  # cells per pass of the per-sample part

    def __init__(self, in_channels: int, latent_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.features = nn.Linear(in_channels, hidden)
        self.latent = nn.Linear(latent_dim, hidden, bias=False)
        self.hidden = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(layers))
        self.out = nn.Linear(hidden, NUM_CLASSES)

    def forward(self, features: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """features (B, C, H, W), z (B, N, D) -> candidate logits (B, N, 3, H, W)."""
        b, _, height, width = features.shape
        # Cells are rows (B, P, hidden): each 1x1 conv is then one matrix product with the
        # hidden channels contiguous, and its bias and ReLU fuse into it or run in place, about
        # twice as fast on CPU as channel-first maps with their separate bias and ReLU passes.
        f = self.features(features.flatten(2).transpose(1, 2))                 # (B, P, hidden), once
        bias = self.latent(z)[:, :, None]                                   # (B, N, 1, hidden)
        out = f.new_empty(b, z.shape[1], NUM_CLASSES, height * width)
        # Cell chunks keep the (B, N, chunk, hidden) intermediates in cache: at N = 30 on a
        # 128x128 grid that is several times faster on CPU than one pass. Cells are independent.
        for start in range(0, height * width, self.chunk):
            h = torch.relu_(f[:, None, start:start + self.chunk] + bias)     # (B, N, chunk, hidden)
            for layer in self.hidden:
                h = torch.relu_(layer(h))
            out[..., start:start + self.chunk] = self.out(h).transpose(-1, -2)
        return out.view(b, z.shape[1], NUM_CLASSES, height, width)


class PlainHead(nn.Module):
    """The deterministic head: 1x1 conv, ReLU, 1x1 conv to class logits."""

    def __init__(self, in_channels: int, hidden: int) -> None:
        super().__init__()
        self.hidden = nn.Linear(in_channels, hidden)
        self.out = nn.Linear(hidden, NUM_CLASSES)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """features (B, C, H, W) -> logits (B, 3, H, W)."""
        h = torch.relu(pointwise(self.hidden, features.flatten(2)))
        return pointwise(self.out, h).view(features.shape[0], NUM_CLASSES, *features.shape[2:])
