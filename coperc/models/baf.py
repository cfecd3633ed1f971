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
    3. (Eq. 13) Spatial attention S = ReLU(conv([avg_n P_n, max_n P_n])): the candidates are the
       channels that are average- and max-pooled, per class, so S sees in every cell how far the
       most confident candidate stands above the average one. Applied to the g-weighted
       candidates it gives A = sum_n g_n S P_n = S M.
    4. A final conv over [M, A] adds a correction to logit(M). It starts at zero, so an untrained
       BAF is exactly the g-weighted mean and learns the spatial part from there.
    Pooling over the candidates rather than over each candidate's classes makes the spatial part
    run once per frame instead of once per candidate: per candidate only the pooling passes and
    the weighted sum remain.
    """

    def __init__(self, hidden: int, kernel: int) -> None:
        super().__init__()
        self.score = nn.Sequential(nn.Linear(2 * NUM_CLASSES, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.spatial = nn.Conv2d(2 * NUM_CLASSES, NUM_CLASSES, kernel, padding=kernel // 2)
        self.out = nn.Conv2d(2 * NUM_CLASSES, NUM_CLASSES, kernel, padding=kernel // 2)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, probs: torch.Tensor) -> torch.Tensor:
        """candidate probabilities (B, N, 3, H, W) -> fused logits (B, 3, H, W)."""
        b, n, classes, height, width = probs.shape
        cells = probs.flatten(3)                                                          # (B, N, 3, HW)
        g = self.score(torch.cat([cells.mean(-1), cells.amax(-1)], dim=-1)).softmax(dim=1)  # (B, N, 1)
        stack = probs.flatten(2)                                                          # (B, N, 3HW)
        # the g-weighted mean and the plain average of the candidates in one pass over them
        weights = torch.cat([g.transpose(1, 2), torch.full_like(g.transpose(1, 2), 1.0 / n)], dim=1)  # (B, 2, N)
        mean, average = torch.bmm(weights, stack).view(b, 2, classes, height, width).unbind(1)
        pooled = torch.cat([average, stack.amax(dim=1).view(b, classes, height, width)], dim=1)
        attended = torch.relu(self.spatial(pooled)) * mean
        return torch.logit(mean, eps=_EPS) + self.out(torch.cat([mean, attended], dim=1))


class MeanFusion(nn.Module):
    """The ablation without BAF: the plain mean of the candidates' probabilities (Monte-Carlo mean)."""

    def forward(self, probs: torch.Tensor) -> torch.Tensor:
        """candidate probabilities (B, N, 3, H, W) -> logit of their mean (B, 3, H, W)."""
        return torch.logit(probs.mean(dim=1), eps=_EPS)
