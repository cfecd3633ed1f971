"""CVT-style cross-view encoder: multi-camera image features -> BEV feature x (B, C, h, w).

Geometry (all in the vehicle frame: x forward, y left, z up, metres):
- camera centre c = translation of cam_to_ego;
- for each feature cell, the point d = cam_to_ego [K^-1 (u, v, 1), 1] one metre in front of the
  camera along that cell's ray, so d - c is the ray direction;
- BEV query positions are the query-grid cell centres (coperc.geometry.BevGrid convention).
Like CVT, d, c and the BEV xy go through separate linear (1x1 conv) embeddings and the camera
embedding is subtracted: key = normalise(embed(d) - embed(c)) + projected features,
query = normalise(embed(xy) - embed(c)) + the learned BEV query. The query therefore differs
per camera, and one softmax runs over all cameras' keys jointly. Coordinates are divided by the
grid's half extent so that the embeddings see O(1) inputs.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from coperc.geometry import BevGrid
from coperc.models.backbone import BasicBlock, ResNetBackbone
from coperc.models.config import ModelConfig


def bev_cell_centres(grid: BevGrid) -> torch.Tensor:
    """(h * w, 2) vehicle-frame (x, y) of the grid's cell centres, row-major, float32."""
    return torch.from_numpy(grid.cell_centres()).reshape(-1, 2).float()


def pixel_rays(pixel_to_ego: torch.Tensor, centres: torch.Tensor,
               feature_hw: tuple[int, int], image_hw: tuple[int, int]) -> torch.Tensor:
    """Vehicle-frame points at unit depth on the ray through each feature cell's centre.

    pixel_to_ego (B, N, 3, 3) = R K^-1 (camera rotation of cam_to_ego times the inverse intrinsics,
    see `camera_geometry`), centres (B, N, 3) the camera centres. Feature cell (a, b) of an (hf, wf)
    map covers image pixel centre u = (b + 0.5) W / wf - 0.5, v = (a + 0.5) H / hf - 0.5 (integer u, v
    are pixel centres, as K assumes). Returns (B, N, hf * wf, 3), row-major over (a, b).
    """
    (hf, wf), (h, w) = feature_hw, image_hw
    dtype, device = pixel_to_ego.dtype, pixel_to_ego.device
    v = (torch.arange(hf, dtype=dtype, device=device) + 0.5) * (h / hf) - 0.5
    u = (torch.arange(wf, dtype=dtype, device=device) + 0.5) * (w / wf) - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pixels = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1).reshape(-1, 3)   # (K, 3)
    return pixels @ pixel_to_ego.transpose(-1, -2) + centres[:, :, None]


def camera_geometry(intrinsics: torch.Tensor, cam_to_ego: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """intrinsics (B, N, 3, 3), cam_to_ego (B, N, 4, 4) -> (pixel_to_ego = R K^-1 (B, N, 3, 3), centres (B, N, 3))."""
    return cam_to_ego[..., :3, :3] @ torch.linalg.inv(intrinsics), cam_to_ego[..., :3, 3]


class CrossViewAttention(nn.Module):
    """Multi-head cross-attention from BEV queries to every camera's feature tokens, + residual and MLP."""

    def __init__(self, dim: int, heads: int, feature_channels: int, mlp_ratio: int, chunk: int) -> None:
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
        self.norm_out = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, features: torch.Tensor, bev_xy: torch.Tensor,
                centres: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        """Refine BEV tokens.

        x (B, Q, D) BEV tokens; features (B, N, C, hf, wf); bev_xy (Q, 2); centres (B, N, 3);
        rays (B, N, hf * wf, 3); coordinates already scaled. Returns (B, Q, D).
        """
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
        return self.norm_out(z)


class CrossViewEncoder(nn.Module):
    """Backbone + a learned BEV query refined by cross-view attention at each backbone scale."""

    def __init__(self, backbone: ResNetBackbone, query_grid: BevGrid, dim: int, heads: int,
                 mlp_ratio: int, strides: Sequence[int], chunk: int, metres: float) -> None:
        """`query_grid` sets the query size and positions; coordinates are divided by `metres`."""
        super().__init__()
        self.backbone = backbone
        self.strides = tuple(strides)
        self.query_hw = (query_grid.height, query_grid.width)
        self.metres = metres
        # derived from the config, so not part of the state dict
        self.register_buffer("bev_xy", bev_cell_centres(query_grid) / metres, persistent=False)
        self.query = nn.Parameter(0.1 * torch.randn(query_grid.height * query_grid.width, dim))
        self.layers = nn.ModuleList(
            CrossViewAttention(dim, heads, backbone.channels[s], mlp_ratio, chunk) for s in self.strides)
        self.blocks = nn.ModuleList(BasicBlock(dim, dim) for _ in self.strides)

    @classmethod
    def from_config(cls, cfg: ModelConfig) -> CrossViewEncoder:
        """Build the encoder (and its backbone) a ModelConfig describes."""
        return cls(ResNetBackbone(cfg.backbone_widths, cfg.backbone_blocks), cfg.query_grid,
                   cfg.embed_dim, cfg.heads, cfg.mlp_ratio, cfg.attend_strides, cfg.attention_chunk,
                   max(cfg.grid.extent))

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
        """images (B, N, 3, H, W) in [0, 1], intrinsics (B, N, 3, 3), cam_to_ego (B, N, 4, 4) -> x (B, D, h, w)."""
        b, n = images.shape[:2]
        image_hw = images.shape[-2:]
        features = self.backbone(images.flatten(0, 1))
        pixel_to_ego, centres = camera_geometry(intrinsics, cam_to_ego)
        x = self.query.expand(b, -1, -1)
        h, w = self.query_hw
        for stride, layer, block in zip(self.strides, self.layers, self.blocks):
            f = features[stride]
            f = f.reshape(b, n, *f.shape[1:])
            rays = pixel_rays(pixel_to_ego, centres, f.shape[-2:], image_hw) / self.metres
            x = layer(x, f, self.bev_xy, centres / self.metres, rays)
            # a residual conv block mixes neighbouring BEV cells between attention rounds
            x = block(x.transpose(1, 2).reshape(b, -1, h, w)).flatten(2).transpose(1, 2)
        return x.transpose(1, 2).reshape(b, -1, h, w)
