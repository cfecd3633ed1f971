"""Fusion of N BEV candidates into one map: BEV attention fusion (BAF, paper Eq. 11-13) or a plain mean.

Both take candidate confidence maps (probabilities, B x N x 3 x H x W, as they also arrive from
peers) and return fused logits (B, 3, H, W); BAF also fuses candidates that count only inside a
mask (a peer's view, when the ego fuses across vehicles: coperc.fusion.strategies.CooperativeBAF). Everything BAF does per candidate is per cell or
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

    per_candidate False computes step 3 once, on the weighted mean: S = ReLU(conv([mean_c M,
    max_c M])) and A = S M. Per candidate only the pooled descriptor and the weighted sum are
    left, two cheap passes, where the per-candidate spatial conv costs as much as the rest of BAF.
    """

    def __init__(self, hidden: int, kernel: int, per_candidate: bool = True) -> None:
        super().__init__()
        self.per_candidate = per_candidate
        self.score = nn.Sequential(nn.Linear(2 * NUM_CLASSES, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.spatial = nn.Conv2d(2, 1, kernel, padding=kernel // 2)
        self.out = nn.Conv2d(2 * NUM_CLASSES, NUM_CLASSES, kernel, padding=kernel // 2)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, probs: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """candidate probabilities (B, N, 3, H, W) -> fused logits (B, 3, H, W).

        valid (B, N, H, W) bool, optional: candidate n counts only where valid[:, n] (a peer's
        candidates outside its view, when BAF fuses across vehicles). With every mask True the
        result is the unmasked one to float round-off. With masks, each step skips invalid cells:
        - a candidate's pooled descriptor (per-class mean and max) is taken over its valid cells,
          so a peer's score reflects what it saw, not the size of its blind area;
        - the global weights g_n = softmax_n(score_n) become, per cell, a softmax over the
          candidates valid there: where all are valid exactly g_n, elsewhere the BAF of the subset
          that sees the cell. A candidate's weight is exactly 0 where it is invalid;
        - invalid cells are zeroed before the spatial-attention conv, as its zero padding treats
          the map's own edge, so a peer's view boundary acts like a map edge.
        The final conv over [M, A] still mixes neighbouring cells, so within kernel // 2 cells of a
        peer's view boundary the result may differ from the ego's alone even on the ego's side.
        """
        if valid is None:
            descriptor = torch.cat([probs.mean(dim=(3, 4)), probs.amax(dim=(3, 4))], dim=-1)  # (B, N, 6)
            g = self.score(descriptor).softmax(dim=1)[..., None, None]                       # (B, N, 1, 1, 1)
            filled = probs
        else:
            valid = valid.to(device=probs.device, dtype=torch.bool)
            filled = torch.where(valid[:, :, None], probs, 0.0)                             # (B, N, 3, H, W)
            count = valid.sum(dim=(2, 3)).clamp_min(1).to(probs.dtype)[..., None]           # (B, N, 1)
            max_desc = torch.where(valid[:, :, None], probs, -torch.inf).amax(dim=(3, 4))
            max_desc = torch.where(torch.isfinite(max_desc), max_desc, 0.0)                 # an all-invalid candidate
            score = self.score(torch.cat([filled.sum(dim=(3, 4)) / count, max_desc], dim=-1)).squeeze(-1)
            g = torch.where(valid, score[..., None, None], -torch.inf).softmax(dim=1)[:, :, None]  # (B, N, 1, H, W)
        if self.per_candidate:
            pooled = torch.stack([filled.mean(dim=2), filled.amax(dim=2)], dim=2)          # (B, N, 2, H, W)
            s = torch.relu(self.spatial(pooled.flatten(0, 1))).unflatten(0, probs.shape[:2])  # (B, N, 1, H, W)
            weighted = g * filled
            mean = weighted.sum(dim=1)
            attended = (weighted * s).sum(dim=1)
        else:
            if valid is None:  # one weight per candidate: a batched matrix product, one pass over them
                mean = torch.bmm(g.flatten(1)[:, None], probs.flatten(2)).view(probs.shape[:1] + probs.shape[2:])
            else:
                mean = (g * filled).sum(dim=1)                                              # (B, 3, H, W)
            s = torch.relu(self.spatial(torch.stack([mean.mean(dim=1), mean.amax(dim=1)], dim=1)))
            attended = s * mean
        return torch.logit(mean, eps=_EPS) + self.out(torch.cat([mean, attended], dim=1))


class CandidateMean(nn.Module):
    """The ablation without BAF: the plain mean of the candidates' probabilities (Monte-Carlo mean)."""

    def forward(self, probs: torch.Tensor) -> torch.Tensor:
        """candidate probabilities (B, N, 3, H, W) -> logit of their mean (B, 3, H, W)."""
        return torch.logit(probs.mean(dim=1), eps=_EPS)
