"""Fusion of N BEV candidates into one map: BEV attention fusion (BAF, paper Eq. 11-13) or a plain mean.

Both take candidate confidence maps (probabilities, B x N x 3 x H x W, as they also arrive from
peers) and return fused logits (B, 3, H, W). Everything BAF does per candidate is per cell or
pooled, so its cost is linear in N and in the map size: no attention matrix over cells is formed.
"""

from __future__ import annotations

import torch
from torch import nn

from coperc.models.config import NUM_CLASSES

_EPS = 1e-6  # probabilities are clamped to [eps, 1 - eps] before taking logits


class BevAttentionFusion(nn.Module):
    """BAF: global per-candidate weights, their weighted mean, spatial attention, a final conv.

    1. (Eq. 11) Each candidate P_n is pooled to a descriptor (per-class mean and max over the map)
       and scored by a small MLP; a softmax over the candidates gives global weights g_n.
    2. (Eq. 12) The weighted mean of the confidence maps M = sum_n g_n P_n.
    3. (Eq. 13) Spatial attention S_n = ReLU(conv([mean_c P_n, max_c P_n])) from channel-wise
       average and max pooling, applied to the candidates: A = sum_n g_n S_n P_n.
    4. A final conv over [M, A] adds a correction to logit(M). It starts at zero, so an untrained
       BAF is exactly the g-weighted mean and learns the spatial part from there.
    """

    def __init__(self, hidden: int, kernel: int) -> None:
        super().__init__()
        self.score = nn.Sequential(nn.Linear(2 * NUM_CLASSES, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.spatial = nn.Conv2d(2, 1, kernel, padding=kernel // 2)
        self.out = nn.Conv2d(2 * NUM_CLASSES, NUM_CLASSES, kernel, padding=kernel // 2)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, probs: torch.Tensor) -> torch.Tensor:
        """candidate probabilities (B, N, 3, H, W) -> fused logits (B, 3, H, W)."""
        descriptor = torch.cat([probs.mean(dim=(3, 4)), probs.amax(dim=(3, 4))], dim=-1)  # (B, N, 6)
        g = self.score(descriptor).softmax(dim=1)[..., None, None]                       # (B, N, 1, 1, 1)
        pooled = torch.stack([probs.mean(dim=2), probs.amax(dim=2)], dim=2)               # (B, N, 2, H, W)
        s = torch.relu(self.spatial(pooled.flatten(0, 1))).unflatten(0, probs.shape[:2])  # (B, N, 1, H, W)
        weighted = g * probs
        mean = weighted.sum(dim=1)
        attended = (weighted * s).sum(dim=1)
        return torch.logit(mean, eps=_EPS) + self.out(torch.cat([mean, attended], dim=1))


class MeanFusion(nn.Module):
    """The ablation without BAF: the plain mean of the candidates' probabilities (Monte-Carlo mean)."""

    def forward(self, probs: torch.Tensor) -> torch.Tensor:
        """candidate probabilities (B, N, 3, H, W) -> logit of their mean (B, 3, H, W)."""
        return torch.logit(probs.mean(dim=1), eps=_EPS)
