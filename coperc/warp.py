"""Warping BEV maps from a sender's grid into the ego's grid (same `BevGrid`, different vehicle).

The sampling grid is one affine map per agent, derived from the grid convention of
docs/conventions.md (cell (i, j) centre x = (H/2 - i - 0.5) r, y = (W/2 - j - 0.5) r) and the
normalised coordinates of `grid_sample` with align_corners=False (u = (2 j + 1) / W - 1 for the
column, v = (2 i + 1) / H - 1 for the row, so u = v = +-1 are the outer cell edges):

    ego (u, v)  --D-->  ego vehicle (x, y)  --ego_to_agent-->  sender vehicle (x, y)  --M-->  sender (u, v)

    D = [[0, -H r / 2], [-W r / 2, 0]]  (x = -v H r / 2, y = -u W r / 2),   M = D^-1.

Only the ground-plane (2-D) part of the transform is used: points are taken at z = 0 in the
ego frame. An ego cell is valid when its centre falls strictly inside the sender's grid
(|u|, |v| < 1); there the values are sampled with padding_mode='border', so a valid cell near
the sender's edge never blends with a fictitious zero beyond it. Invalid cells carry border
values too and must be ignored through the mask: outside a sender's view is unknown, not
background. A transform that is the identity (to 1e-9) returns its input unchanged.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from coperc.geometry import BevGrid

_MODES = ("bilinear", "nearest")
_IDENTITY_ATOL = 1e-9  # metres / radians: a transform this close to the identity is not resampled


def _as_transform(t: np.ndarray | torch.Tensor) -> torch.Tensor:
    out = torch.as_tensor(np.asarray(t) if not isinstance(t, torch.Tensor) else t)
    out = out.detach().to(device="cpu", dtype=torch.float64)
    if out.shape[-2:] != (4, 4):
        raise ValueError(f"expected 4x4 transforms, got shape {tuple(out.shape)}")
    return out


def _rigid_inverse(t: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid 4x4 transforms (..., 4, 4), float64."""
    rot_t = t[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(t)
    out[..., :3, :3] = rot_t
    out[..., :3, 3:] = -rot_t @ t[..., :3, 3:]
    out[..., 3, 3] = 1.0
    return out


def _sampling_grid(ego_to_agent: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """(K, 4, 4) ego-to-sender transforms -> (K, H, W, 2) float64 sender (u, v) of each ego cell."""
    h, w, r = grid.height, grid.width, grid.resolution
    d = torch.tensor([[0.0, -h * r / 2.0], [-w * r / 2.0, 0.0]], dtype=torch.float64)
    m = torch.tensor([[0.0, -2.0 / (w * r)], [-2.0 / (h * r), 0.0]], dtype=torch.float64)
    rot = ego_to_agent[:, :2, :2]
    trans = ego_to_agent[:, :2, 3:]
    theta = torch.cat([m @ rot @ d, m @ trans], dim=-1)  # (K, 2, 3)
    return F.affine_grid(theta, [theta.shape[0], 1, h, w], align_corners=False)


def warp(
    maps: torch.Tensor, agent_to_ego: np.ndarray | torch.Tensor, grid: BevGrid, *, mode: str = "bilinear"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resample maps (*batch, C, H, W), each on its agent's grid, onto the ego's grid.

    agent_to_ego: (*batch, 4, 4) transforms from each agent's vehicle frame to the ego's
    (docs/conventions.md: the per-agent transform), e.g. (A, 4, 4) for maps (A, C, H, W).
    Returns (warped (*batch, C, H, W) in maps' dtype, valid (*batch, H, W) bool).
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    if maps.dim() < 3 or tuple(maps.shape[-2:]) != (grid.height, grid.width):
        raise ValueError(f"maps must be (..., C, {grid.height}, {grid.width}), got {tuple(maps.shape)}")
    batch = tuple(maps.shape[:-3])
    transforms = _as_transform(agent_to_ego)
    if tuple(transforms.shape[:-2]) != batch:
        raise ValueError(f"agent_to_ego must be {batch + (4, 4)} for maps {tuple(maps.shape)}, got {tuple(transforms.shape)}")
    flat_maps = maps.reshape((-1,) + tuple(maps.shape[-3:]))
    ego_to_agent = _rigid_inverse(transforms.reshape(-1, 4, 4))
    sample = _sampling_grid(ego_to_agent, grid)                                   # (K, H, W, 2) float64
    valid = (sample.abs() < 1.0).all(dim=-1)
    warped = F.grid_sample(
        flat_maps, sample.to(device=maps.device, dtype=maps.dtype),
        mode=mode, padding_mode="border", align_corners=False,
    )
    identity = (ego_to_agent - torch.eye(4, dtype=torch.float64)).abs().amax(dim=(-2, -1)) <= _IDENTITY_ATOL
    if identity.any():  # no resampling round-off for the ego itself or a co-located sender
        keep = identity.to(maps.device)
        warped = torch.where(keep[:, None, None, None], flat_maps, warped)
        valid = valid | identity[:, None, None]
    valid = valid.to(maps.device)
    return warped.reshape(maps.shape), valid.reshape(batch + (grid.height, grid.width))


def warp_to_ego(
    maps: torch.Tensor,
    sender_pose: np.ndarray | torch.Tensor,
    ego_pose: np.ndarray | torch.Tensor,
    grid: BevGrid,
    *,
    mode: str = "bilinear",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp one sender's maps (..., C, H, W) into the ego's frame.

    sender_pose: the sender's vehicle-to-world pose at capture time (a noisy pose is simply a
    perturbed one); ego_pose: the ego's vehicle-to-world pose now. A late message is therefore
    placed where the sender was, as on the road. Returns (warped (..., C, H, W), valid (H, W) bool).
    """
    agent_to_ego = _rigid_inverse(_as_transform(ego_pose)) @ _as_transform(sender_pose)
    flat = maps.reshape((-1,) + tuple(maps.shape[-3:]))
    warped, valid = warp(flat, agent_to_ego.expand(flat.shape[0], 4, 4), grid, mode=mode)
    return warped.reshape(maps.shape), valid[0]
