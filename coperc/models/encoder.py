"""CVT-style cross-view encoder: multi-camera image features -> BEV feature x (B, C, h, w).

A learned BEV query on `query_grid` (cell centres in the coperc.geometry.BevGrid convention)
is refined by one cross-view attention layer per backbone scale in `attend_strides`, each
followed by a residual conv block that mixes neighbouring BEV cells. The layers are CVT's dense
attention or the geometric one (`ModelConfig.geometric_prior`, see attention.py). Optional global
layers (`ModelConfig.global_strides`) then add what every query sees densely of the backbone's
coarse maps: residuals that start at zero.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from coperc.geometry import BevGrid
from coperc.models.attention import CrossViewAttention, ProjectedCrossViewAttention
from coperc.models.backbone import BasicBlock, FeatureMerge, ResNetBackbone
from coperc.models.config import ModelConfig
from coperc.models.image_head import ImageHead
from coperc.models.views import Views


def bev_cell_centres(grid: BevGrid) -> torch.Tensor:
    """(h * w, 2) vehicle-frame (x, y) of the grid's cell centres, row-major, float32."""
    return torch.from_numpy(grid.cell_centres()).reshape(-1, 2).float()


class CrossViewEncoder(nn.Module):
    """Backbone + a learned BEV query refined by cross-view attention at each backbone scale."""

    def __init__(self, backbone: ResNetBackbone, query_grid: BevGrid, dim: int, strides: Sequence[int],
                 layers: Sequence[nn.Module], metres: float, neck: FeatureMerge | None = None,
                 image_head: ImageHead | None = None, global_strides: Sequence[int] = (),
                 global_layers: Sequence[nn.Module] = ()) -> None:
        """layers[k] attends to the features at strides[k] (the backbone's, or the neck's merged map);
        coordinates are divided by `metres`. `image_head` (training only) supervises the features
        of the first of them in image space. global_layers[k] then adds to the tokens what it reads
        of the backbone's own map at global_strides[k]."""
        super().__init__()
        if len(layers) != len(strides):
            raise ValueError(f"CrossViewEncoder: {len(layers)} attention layers for {len(strides)} strides")
        if len(global_layers) != len(global_strides):
            raise ValueError(f"CrossViewEncoder: {len(global_layers)} global layers for {len(global_strides)} strides")
        self.backbone, self.neck, self.image_head = backbone, neck, image_head
        self.strides = tuple(strides)
        self.query_hw = (query_grid.height, query_grid.width)
        self.metres = metres
        # derived from the config, so not part of the state dict
        self.register_buffer("bev_xy", bev_cell_centres(query_grid), persistent=False)
        self.query = nn.Parameter(0.1 * torch.randn(query_grid.height * query_grid.width, dim))
        self.layers = nn.ModuleList(layers)
        self.blocks = nn.ModuleList(BasicBlock(dim, dim) for _ in self.strides)
        self.global_strides = tuple(global_strides)
        self.global_layers = nn.ModuleList(global_layers)

    @classmethod
    def from_config(cls, cfg: ModelConfig) -> CrossViewEncoder:
        """Build the encoder (its backbone and attention layers) a ModelConfig describes."""
        backbone = ResNetBackbone(cfg.backbone_widths, cfg.backbone_blocks)
        neck = FeatureMerge(backbone.channels, cfg.neck_strides, cfg.embed_dim) if cfg.neck_strides else None
        channels = {min(cfg.neck_strides): cfg.embed_dim} if neck else backbone.channels
        args = (cfg.embed_dim, cfg.heads)
        layers = [ProjectedCrossViewAttention(*args, channels[s], cfg.mlp_ratio, cfg.pillar_heights)
                  if cfg.geometric_prior else
                  CrossViewAttention(*args, channels[s], cfg.mlp_ratio, cfg.attention_chunk)
                  for s in cfg.attend_strides]
        first = cfg.attend_strides[0]
        image_head = (ImageHead(channels[first], first) if cfg.image_depth_weight or cfg.image_class_weight
                      else None)
        global_layers = [CrossViewAttention(*args, backbone.channels[s], cfg.mlp_ratio, cfg.attention_chunk,
                                            starts_at_zero=True) for s in cfg.global_strides]
        return cls(backbone, cfg.query_grid, cfg.embed_dim, cfg.attend_strides, layers, max(cfg.grid.extent), neck,
                   image_head, cfg.global_strides, global_layers)

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor,
                return_image_features: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """images (B, N, 3, H, W) in [0, 1], intrinsics (B, N, 3, 3), cam_to_ego (B, N, 4, 4) -> x (B, D, h, w);
        with `return_image_features` also the camera features the first layer attends to
        (B * N, C, h', w'), for `image_losses`."""
        b, n = images.shape[:2]
        backbone_features = self.backbone(images.flatten(0, 1))
        features = backbone_features if self.neck is None else self.neck(backbone_features)
        views = Views(intrinsics, cam_to_ego, tuple(images.shape[-2:]), self.metres)
        x = self.query.expand(b, -1, -1)
        h, w = self.query_hw
        for stride, layer, block in zip(self.strides, self.layers, self.blocks):
            f = features[stride]
            x = layer(x, f.reshape(b, n, *f.shape[1:]), self.bev_xy, views)
            x = block(x.transpose(1, 2).reshape(b, -1, h, w)).flatten(2).transpose(1, 2)
        for stride, layer in zip(self.global_strides, self.global_layers):
            f = backbone_features[stride]
            x = layer(x, f.reshape(b, n, *f.shape[1:]), self.bev_xy, views)
        x = x.transpose(1, 2).reshape(b, -1, h, w)
        return (x, features[self.strides[0]]) if return_image_features else x

    def image_losses(self, features: torch.Tensor, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The image head's terms when it exists and the batch holds "depth" and "pixel_labels", else {}."""
        if self.image_head is None or "depth" not in batch or "pixel_labels" not in batch:
            return {}
        return self.image_head.losses(features, batch["depth"], batch["pixel_labels"])
