"""The cameras of a batch as the cross-view layers see them: rays through feature cells, projections of points.

All in the vehicle frame (x forward, y left, z up, metres); cameras are OpenCV-style (x right,
y down, z forward) with intrinsics K.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Views:
    """The cameras of one batch as a cross-view layer needs them (vehicle frame, metres).

    intrinsics (B, N, 3, 3), cam_to_ego (B, N, 4, 4), image_hw the images' (H, W) in pixels;
    `metres` divides coordinates before they are embedded, so the embeddings see O(1) inputs.
    """

    intrinsics: torch.Tensor
    cam_to_ego: torch.Tensor
    image_hw: tuple[int, int]
    metres: float

    @property
    def centres(self) -> torch.Tensor:
        """(B, N, 3) camera centres."""
        return self.cam_to_ego[..., :3, 3]

    @property
    def pixel_to_ego(self) -> torch.Tensor:
        """(B, N, 3, 3) R K^-1: a pixel (u, v, 1) to its ray direction in the vehicle frame."""
        return camera_geometry(self.intrinsics, self.cam_to_ego)[0]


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


MIN_DEPTH_M = 0.1  # points closer to the camera plane than this are not seen by that camera


def project_to_cameras(points: torch.Tensor, views: Views) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project vehicle-frame points into every camera.

    points (P, 3) metres, vehicle frame. Returns pixels (B, N, P, 2) as continuous (u, v) image
    coordinates in the simulator's and OPV2V's convention (the image spans [0, W] x [0, H], pixel
    (r, c) has its centre at (c + 0.5, r + 0.5)), depth (B, N, P) along the optical axis, and
    visible (B, N, P): in front of the camera and inside the image.
    """
    rotation, centres = views.cam_to_ego[..., :3, :3], views.cam_to_ego[..., :3, 3]
    in_camera = (points - centres[:, :, None]) @ rotation                    # R^T (p - c), (B, N, P, 3)
    depth = in_camera[..., 2]
    homogeneous = in_camera @ views.intrinsics.transpose(-1, -2)
    pixels = homogeneous[..., :2] / depth.clamp_min(MIN_DEPTH_M)[..., None]
    h, w = views.image_hw
    u, v = pixels.unbind(-1)
    visible = (depth > MIN_DEPTH_M) & (u >= 0) & (u <= w) & (v >= 0) & (v <= h)
    return pixels, depth, visible
