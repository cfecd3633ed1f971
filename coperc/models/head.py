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
    """The latent-injection head: per cell, mean logits a and D latent directions B; candidate n = a + B z_n.

    A per-cell MLP over the decoder features (`layers` hidden 1x1 convs, then one output conv)
    gives, once per frame, 3 x (1 + D) channels per cell: the class logits a and, for each latent
    dimension d, how far a unit of z_d moves them (B_d). The latent therefore enters linearly in
    logit space, with a feature-dependent direction in every cell, as in low-rank stochastic
    segmentation: candidates differ where the features say the scene is ambiguous. Per sample
    that is a (1 + D)-term sum per cell, one batched matmul for all N samples, which is what keeps
    N = 30 candidates on a 128 x 128 grid within a few milliseconds on one CPU core.
    """

    def __init__(self, in_channels: int, latent_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        widths = [in_channels] + [hidden] * layers
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.out = nn.Linear(widths[-1], NUM_CLASSES * (1 + latent_dim))

    def directions(self, features: torch.Tensor) -> torch.Tensor:
        """features (B, C, H, W) -> (B, 1 + D, 3 * H * W): row 0 the mean logits a, row 1 + d the direction B_d."""
        h = features.flatten(2)
        for layer in self.hidden:
            h = torch.relu(pointwise(layer, h))
        return pointwise(self.out, h).view(features.shape[0], self.out.out_features // NUM_CLASSES, -1)

    def forward(self, features: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """features (B, C, H, W), z (B, N, D) -> candidate logits (B, N, 3, H, W)."""
        b, _, height, width = features.shape
        coefficients = torch.cat([z.new_ones(z.shape[:2] + (1,)), z], dim=-1)   # (B, N, 1 + D)
        logits = torch.bmm(coefficients, self.directions(features))              # (B, N, 3 * H * W)
        return logits.view(b, z.shape[1], NUM_CLASSES, height, width)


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
