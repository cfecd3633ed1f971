"""Output heads: TVB's latent-injection heads ("fcomb", per cell or coarse) and the CVT baseline's plain head."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from coperc.models.config import NUM_CLASSES


def pointwise(layer: nn.Linear, h: torch.Tensor) -> torch.Tensor:
    """A 1x1 conv on channel-first maps (..., Cin, P) -> (..., Cout, P), written as a matmul.

    With a few channels and many maps this is far faster on CPU than conv2d's kernels.
    """
    return torch.matmul(layer.weight, h) + layer.bias[:, None]


def latent_rows(z: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """The latent each cell of an H x W grid sees, as rows: (B, N, 1, D) for one z per scene, (B, N, H*W, D) for a map.

    z (B, N, D) is one latent per sample; z (B, N, h, w, D) a latent map (cell-major, as a spatial
    LatentEncoder's samples reshape), resized bilinearly to H x W when its grid is another.
    """
    if z.ndim == 3:
        return z[:, :, None]
    b, n, h, w, d = z.shape
    if (h, w) == (height, width):      # already one row per cell, in the grid's row-major order
        return z.reshape(b, n, h * w, d)
    maps = F.interpolate(z.permute(0, 1, 4, 2, 3).reshape(b * n, d, h, w), size=(height, width),
                         mode="bilinear", align_corners=False)
    return maps.reshape(b, n, d, height * width).transpose(-1, -2)


class LatentHead(nn.Module):
    """Tile z over H x W, concatenate it to the decoder features, 1x1 convs to class logits.

    The first 1x1 conv over [features, tiled z] is split into its feature half (run once per
    frame) and its latent half (on constant channels a 1x1 conv is a per-sample bias, a linear
    map of z). That is the same function as the concatenation, but per sample only an add, a ReLU
    and `layers` + 1 small 1x1 convs run, batched over all N samples at once.

    With latent_dim 0 it has no latent input: `forward(features)` is a deterministic per-cell MLP
    (N = 1), the mean part of `CoarseLatentHead`. A latent map (spatial latent) gives every cell
    its own bias instead of one per sample.
    """

    chunk = 1024  # cells per pass of the per-sample part

    def __init__(self, in_channels: int, latent_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.features = nn.Linear(in_channels, hidden)
        self.latent = nn.Linear(latent_dim, hidden, bias=False) if latent_dim else None
        self.hidden = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(layers))
        self.out = nn.Linear(hidden, NUM_CLASSES)

    def forward(self, features: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """features (B, C, H, W), z (B, N, D) or a latent map (B, N, h, w, D) -> logits (B, N, 3, H, W); no z: N = 1."""
        if (z is None) != (self.latent is None):
            raise ValueError("LatentHead: z is needed exactly when the head has a latent input (latent_dim > 0)")
        b, _, height, width = features.shape
        # Cells are rows (B, P, hidden): each 1x1 conv is then one matrix product with the
        # hidden channels contiguous, and its bias and ReLU fuse into it or run in place, about
        # twice as fast on CPU as channel-first maps with their separate bias and ReLU passes.
        f = self.features(features.flatten(2).transpose(1, 2))[:, None]        # (B, 1, P, hidden), once
        bias = self.latent(latent_rows(z, height, width)) if z is not None else None  # (B, N, 1 or P, hidden)
        per_cell = bias is not None and bias.shape[2] > 1
        samples = z.shape[1] if z is not None else 1
        out = f.new_empty(b, samples, NUM_CLASSES, height * width)
        # Cell chunks keep the (B, N, chunk, hidden) intermediates in cache: at N = 30 on a
        # 128x128 grid that is several times faster on CPU than one pass. Cells are independent.
        for start in range(0, height * width, self.chunk):
            cells = f[:, :, start:start + self.chunk]
            if bias is None:
                h = torch.relu(cells)
            else:                                                            # (B, N, chunk, hidden)
                h = torch.relu_(cells + (bias[:, :, start:start + self.chunk] if per_cell else bias))
            for layer in self.hidden:
                h = torch.relu_(layer(h))
            out[..., start:start + self.chunk] = self.out(h).transpose(-1, -2)
        return out.view(b, samples, NUM_CLASSES, height, width)


def bilinear_matrix(size_in: int, factor: int) -> torch.Tensor:
    """(size_in * factor, size_in) matrix U with U @ v = 1-D bilinear upsampling of v by `factor`,
    the sampling of F.interpolate(mode="bilinear", align_corners=False): edge values repeat."""
    src = ((torch.arange(size_in * factor, dtype=torch.float64) + 0.5) / factor - 0.5).clamp_min(0.0)
    low = src.floor().long().clamp_max(size_in - 1)
    high = (low + 1).clamp_max(size_in - 1)
    frac = src - low
    u = torch.zeros(size_in * factor, size_in, dtype=torch.float64)
    rows = torch.arange(size_in * factor)
    u.index_put_((rows, low), 1.0 - frac, accumulate=True)
    u.index_put_((rows, high), frac, accumulate=True)
    return u.float()


def upsample_rows(x: torch.Tensor, factor: int) -> torch.Tensor:
    """Bilinear upsampling of the second-last axis by an integer factor, (..., n, W) -> (..., n * factor, W).

    The same sampling as `bilinear_matrix(n, factor) @ x` (and F.interpolate, align_corners=False),
    written as its polyphase form: output row k * factor + j lies a fixed fraction between input
    rows k - 1 and k, or k and k + 1 (clamped at the edges), the same fraction for every k. So each
    of the `factor` phases is one lerp of two shifted views, writing whole rows: at N = 30 on a
    128 x 128 map three times faster on CPU than the matrix product, which spends n multiply-adds
    on each output where two are not zero.
    """
    n = x.shape[-2]
    padded = torch.cat([x[..., :1, :], x, x[..., -1:, :]], dim=-2)        # rows -1 .. n, edges repeated
    phases = []
    for j in range(factor):
        offset = (j + 0.5) / factor - 0.5                                  # in (-0.5, 0.5): source row k + offset
        low, weight = (0, 1.0 + offset) if offset < 0 else (1, offset)  # padded row of the lower tap
        phases.append((padded[..., low:low + n, :], padded[..., low + 1:low + 1 + n, :], weight))
    if torch.is_grad_enabled() and x.requires_grad:
        out = torch.stack([torch.lerp(a, b, w) for a, b, w in phases], dim=-2)
    else:  # without autograd each phase writes straight into its rows of the result
        out = x.new_empty(*x.shape[:-2], n, factor, x.shape[-1])
        for j, (a, b, w) in enumerate(phases):
            torch.lerp(a, b, w, out=out[..., j, :])
    return out.flatten(-3, -2)


class CoarseLatentHead(nn.Module):
    """Mean logits on every cell once, plus a per-sample latent residual on a grid `stride` times coarser.

    candidate n = mean(features) + upsample(residual(avgpool(features), z_n)). Both parts are
    LatentHead MLPs; only the residual, on stride^2 times fewer cells, runs per sample, and its
    bilinear upsampling (`upsample_rows` of a small matrix product) is the only full-grid work per
    sample. That keeps N = 30 candidates nearly as cheap as one on a CPU, where the per-cell
    head costs as much as the rest of the model. The residual's last layer starts at zero, so a
    fresh head gives identical candidates equal to its mean part (which `init_weights` fills from a
    per-cell LatentHead's features, hidden and out layers).
    """

    def __init__(self, in_channels: int, latent_dim: int, hidden: int, layers: int, stride: int,
                 grid_hw: tuple[int, int]) -> None:
        super().__init__()
        self.stride = stride
        self.mean = LatentHead(in_channels, 0, hidden, layers)
        self.residual = LatentHead(in_channels, latent_dim, hidden, layers)
        nn.init.zeros_(self.residual.out.weight)
        nn.init.zeros_(self.residual.out.bias)
        width = grid_hw[1]
        # a constant of the grid, not a weight: kept out of the state dict
        self.register_buffer("cols", bilinear_matrix(width // stride, stride).T.contiguous(), persistent=False)

    def forward(self, features: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """features (B, C, H, W), z (B, N, D) or a latent map (B, N, h, w, D) -> candidate logits (B, N, 3, H, W)."""
        coarse = F.avg_pool2d(features, self.stride)
        residual = self.residual(coarse, z)                                  # (B, N, 3, h, w)
        # across, a matrix product on the narrow coarse maps; down, the polyphase form on full-width rows
        up = upsample_rows(torch.matmul(residual, self.cols), self.stride)   # (B, N, 3, H, W)
        return up.add_(self.mean(features))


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
