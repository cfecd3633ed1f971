"""Cross-view attention from BEV queries to the cameras' feature tokens, dense (CVT) or geometric.

`CrossViewAttention` is CVT's: every BEV query attends to every feature cell of every camera,
and must learn from data where a ground cell appears in an image. Keys carry the embedded ray
direction d - c (d the point one metre along the cell's ray, c the camera centre), queries
the embedded BEV position minus the camera embedding, so the query differs per camera and one
softmax runs over all cameras' keys jointly.

`ProjectedCrossViewAttention` adds a geometric prior (BEVFormer's spatial cross-attention,
without learned offsets): a query cell's pillar is a few points above its ground centre
(`pillar_heights`, metres); each is projected into every camera with K and cam_to_ego, the
key and value maps are sampled bilinearly there, and the query runs one softmax over its
(camera, height) keys that lie in front of a camera and inside its image. The model is told
where each cell appears instead of discovering camera geometry, and the cost is Q x cameras x
heights logits instead of Q x cameras x every feature cell. Keys keep the same positional
term (the ray through the sampled point), so views are still weighed by where they look from.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from coperc.models.views import Views, pixel_rays, project_to_cameras


class CrossViewAttention(nn.Module):
    """Multi-head cross-attention from BEV queries to every camera's feature tokens, + residual and MLP.

    starts_at_zero False is CVT's layer, its output layer-normed. True makes it a residual added to
    the tokens: no output norm, and the attention's and the MLP's last layers start at zero, so a
    fresh layer is the identity (a global-context layer added to a trained encoder).
    """

    def __init__(self, dim: int, heads: int, feature_channels: int, mlp_ratio: int, chunk: int,
                 starts_at_zero: bool = False) -> None:
        super().__init__()
        self.heads, self.chunk = heads, chunk
        self.bev_embed = nn.Linear(2, dim)
        self.img_embed = nn.Linear(3, dim)
        self.cam_embed = nn.Linear(3, dim, bias=False)  # subtracted from the others: one bias is enough
        self.key_proj = nn.Sequential(nn.BatchNorm2d(feature_channels), nn.ReLU(),
                                      nn.Conv2d(feature_channels, dim, 1, bias=False))
        self.val_proj = nn.Sequential(nn.BatchNorm2d(feature_channels), nn.ReLU(),
                                      nn.Conv2d(feature_channels, dim, 1, bias=False))
        self.norm_q, self.norm_k, self.norm_v = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.to_q, self.to_k, self.to_v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))
        self.norm_out = None if starts_at_zero else nn.LayerNorm(dim)
        if starts_at_zero:
            for layer in (self.proj, self.mlp[-1]):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, features: torch.Tensor, bev_xy: torch.Tensor, views: Views) -> torch.Tensor:
        """Refine BEV tokens x (B, Q, D) from features (B, N, C, hf, wf); bev_xy (Q, 2) metres. Returns (B, Q, D)."""
        rays = pixel_rays(views.pixel_to_ego, views.centres, features.shape[-2:], views.image_hw) / views.metres
        centres, bev_xy = views.centres / views.metres, bev_xy / views.metres
        b, n = features.shape[:2]
        q_len, dim = x.shape[1:]
        dh = dim // self.heads
        cam = self.cam_embed(centres)[:, :, None]                                   # (B, N, 1, D)
        query_pos = F.normalize(self.bev_embed(bev_xy) - cam, dim=-1)               # (B, N, Q, D)
        key_pos = F.normalize(self.img_embed(rays) - cam, dim=-1)                   # (B, N, K, D)
        flat = features.flatten(0, 1)
        keys = key_pos + self.key_proj(flat).flatten(2).transpose(1, 2).reshape(key_pos.shape)
        vals = self.val_proj(flat).flatten(2).transpose(1, 2).reshape(key_pos.shape)

        def split(t: torch.Tensor) -> torch.Tensor:  # (B, N, L, D) -> (B, heads, N, L, dh)
            return t.reshape(b, n, -1, self.heads, dh).permute(0, 3, 1, 2, 4)

        q = split(self.to_q(self.norm_q(query_pos + x[:, None]))) * dh ** -0.5
        k = split(self.to_k(self.norm_k(keys)))
        v = split(self.to_v(self.norm_v(vals)))
        outs = []
        for start in range(0, q_len, self.chunk):
            logits = q[:, :, :, start:start + self.chunk] @ k.transpose(-1, -2)  # (B, h, N, Qc, K)
            # One softmax over all cameras' keys (dims N and K): each BEV cell picks the views that
            # see it. Written out so that the big tensor keeps its matmul layout (no permuted copies,
            # reductions over the contiguous K first) and the normalisation is applied to the small
            # (Qc, dh) result rather than to the weights.
            peak = logits.detach().amax(dim=-1, keepdim=True).amax(dim=2, keepdim=True)  # for exp's range only
            weights = logits.sub_(peak).exp_()
            total = weights.sum(dim=-1, keepdim=True).sum(dim=2)                 # (B, h, Qc, 1)
            outs.append((weights @ v).sum(dim=2) / total)                         # (B, h, Qc, dh)
        out = torch.cat(outs, dim=2).transpose(1, 2).reshape(b, q_len, dim)
        z = x + self.proj(out)
        z = z + self.mlp(self.norm_mlp(z))
        return z if self.norm_out is None else self.norm_out(z)


class ProjectedCrossViewAttention(nn.Module):
    """Multi-head attention from each BEV query to the features at its pillar's projections, + residual and MLP.

    Written for CPU cost: the key and value 1x1 projections run on the (small) feature maps before
    sampling, and only the (camera, point) pairs that a camera sees are sampled and scored (with
    the default rig a quarter of them): the rest would get a weight of exactly 0. The softmax over
    a cell's pairs runs as scatter reductions over the pairs' cell index.
    """

    def __init__(self, dim: int, heads: int, feature_channels: int, mlp_ratio: int,
                 pillar_heights: Sequence[float]) -> None:
        super().__init__()
        self.heads = heads
        self.register_buffer("pillar_heights", torch.tensor([float(z) for z in pillar_heights]), persistent=False)
        self.bev_embed = nn.Linear(2, dim)
        self.cam_embed = nn.Linear(3, dim, bias=False)
        self.height_embed = nn.Parameter(torch.zeros(len(pillar_heights), dim))  # which point of the pillar
        self.key_proj = nn.Sequential(nn.BatchNorm2d(feature_channels), nn.ReLU(),
                                      nn.Conv2d(feature_channels, dim, 1))
        self.val_proj = nn.Sequential(nn.BatchNorm2d(feature_channels), nn.ReLU(),
                                      nn.Conv2d(feature_channels, dim, 1))
        self.norm_q, self.to_q = nn.LayerNorm(dim), nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))
        self.norm_out = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, features: torch.Tensor, bev_xy: torch.Tensor, views: Views) -> torch.Tensor:
        """Refine BEV tokens x (B, Q, D) from features (B, N, C, hf, wf); bev_xy (Q, 2) metres. Returns (B, Q, D)."""
        b, n = features.shape[:2]
        q_len, dim = x.shape[1:]
        z_count, heads, dh = len(self.pillar_heights), self.heads, dim // self.heads
        heights = self.pillar_heights.to(bev_xy.dtype)
        points = torch.cat([bev_xy[:, None].expand(-1, z_count, -1),
                            heights[None, :, None].expand(q_len, -1, -1)], dim=-1).reshape(-1, 3)  # (Q Z, 3)
        pixels, _, visible = project_to_cameras(points, views)
        # Only the (camera, point) pairs a camera sees take part (about a quarter of them with the
        # default rig); an unseen pair's weight would be exactly 0, so leaving it out changes nothing.
        bi, ni, pi = visible.nonzero(as_tuple=True)                            # M pairs
        qi = torch.div(pi, z_count, rounding_mode="floor")                     # the query cell of each pair
        cell = bi * q_len + qi                                                 # its (frame, cell) row

        cam = self.cam_embed(views.centres / views.metres)[:, :, None]             # (B, N, 1, D)
        query_pos = F.normalize(self.bev_embed(bev_xy / views.metres) - cam, dim=-1)  # (B, N, Q, D)
        q = self.to_q(self.norm_q(query_pos + x[:, None])) * dh ** -0.5             # (B, N, Q, D)
        q = q.view(b * n * q_len, dim)[(bi * n + ni) * q_len + qi]                    # (M, D)

        flat = features.flatten(0, 1)
        maps = torch.cat([self.key_proj(flat), self.val_proj(flat)], dim=1)        # (B N, 2D, hf, wf)
        sampled = _bilinear_at(maps, bi * n + ni, pixels[bi, ni, pi], views.image_hw)  # (M, 2D)
        keys = sampled[:, :dim] + self.height_embed[pi % z_count]                  # which point of the pillar
        vals = sampled[:, dim:].view(-1, heads, dh)
        logits = (q * keys).view(-1, heads, dh).sum(dim=-1)                       # (M, heads)
        # one softmax over every (camera, height) key of the cell; a cell no camera sees attends to
        # nothing and keeps its query (the residual below)
        peak = logits.new_full((b * q_len, heads), -1e4).scatter_reduce_(
            0, cell[:, None].expand(-1, heads), logits.detach(), "amax")           # for exp's range only
        weights = (logits - peak[cell]).exp()
        total = weights.new_zeros(b * q_len, heads).index_add(0, cell, weights).clamp_min(1e-12)
        out = vals.new_zeros(b * q_len, heads, dh).index_add(0, cell, weights[..., None] * vals)
        out = out / total[..., None]
        z = x + self.proj(out.view(b, q_len, dim))
        z = z + self.mlp(self.norm_mlp(z))
        return self.norm_out(z)


def _bilinear_at(maps: torch.Tensor, map_index: torch.Tensor, pixels: torch.Tensor,
                 image_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples of channel-first maps (L, C, hf, wf) at points: (M, C), one per point.

    Point m reads map `map_index[m]` at continuous image coordinates pixels[m] = (u, v), the image
    spanning [0, W] x [0, H] whatever the maps' stride. Taps outside the map count as 0: the values
    of F.grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False). Written as one
    embedding_bag over the maps' channel-last rows (four taps per point, the bilinear weights as
    per-sample weights): for a few thousand scattered points that fused gather costs a small
    fraction of grid_sample's per-channel loop, or of four separate gathers.
    """
    count, channels, hf, wf = maps.shape
    h, w = image_hw
    table = maps.flatten(2).transpose(1, 2).reshape(count * hf * wf, channels)   # channel-last rows
    fx, fy = pixels[:, 0] * (wf / w) - 0.5, pixels[:, 1] * (hf / h) - 0.5        # feature-cell coordinates
    x0, y0 = fx.floor(), fy.floor()
    ax, ay = fx - x0, fy - y0
    col = x0.long()[:, None] + torch.tensor([0, 1, 0, 1], device=pixels.device)   # taps (y0,x0) (y0,x1) (y1,x0) (y1,x1)
    row = y0.long()[:, None] + torch.tensor([0, 0, 1, 1], device=pixels.device)
    weight = torch.stack([(1 - ay) * (1 - ax), (1 - ay) * ax, ay * (1 - ax), ay * ax], dim=1)
    inside = (col >= 0) & (col < wf) & (row >= 0) & (row < hf)
    index = map_index[:, None] * (hf * wf) + row.clamp(0, hf - 1) * wf + col.clamp(0, wf - 1)
    return F.embedding_bag(index, table, per_sample_weights=weight * inside, mode="sum")
