"""The camera rig every connected vehicle carries: pinhole intrinsics and camera-to-vehicle poses.

Camera axes follow OpenCV (x right, y down, z forward). Pixel (row r, col c) covers
[c, c + 1) x [r, r + 1) in continuous image coordinates, so its centre is (c + 0.5, r + 0.5)
and the principal point (W/2, H/2) is the exact image centre (CARLA/OPV2V's convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coperc.config import CameraMount, CameraSection
from coperc.geometry import invert, rotation_xyz

# Columns are the camera's x (right), y (down), z (forward) axes in the vehicle frame of a
# camera that looks straight ahead: right = -y_vehicle, down = -z_vehicle, forward = +x_vehicle.
_CAMERA_AXES_IN_VEHICLE = np.array(
    [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=np.float64)


def intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """3x3 pinhole matrix from the horizontal field of view; square pixels, centred principal point."""
    focal = (width / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]],
                    dtype=np.float64)


def mount_to_vehicle(mount: CameraMount) -> np.ndarray:
    """4x4 camera-to-vehicle transform of one mount (yaw counter-clockwise, positive pitch down)."""
    # rotation_xyz's pitch turns +x towards -z for a positive angle: exactly "looks down".
    rot = rotation_xyz(0.0, np.radians(mount.pitch_deg), np.radians(mount.yaw_deg))
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = rot @ _CAMERA_AXES_IN_VEHICLE
    out[:3, 3] = (mount.x, mount.y, mount.z)
    return out


@dataclass(frozen=True)
class CameraRig:
    """Ncam pinhole cameras of one size, rigidly mounted on a vehicle.

    K: (Ncam, 3, 3) float64 intrinsics. cam_to_vehicle: (Ncam, 4, 4) float64, OpenCV camera axes.
    """

    names: tuple[str, ...]
    width: int
    height: int
    K: np.ndarray
    cam_to_vehicle: np.ndarray

    @classmethod
    def from_config(cls, section: CameraSection) -> "CameraRig":
        """Build the rig a scenario's `cameras` section describes."""
        k = intrinsics(section.width, section.height, section.fov_deg)
        return cls(
            names=tuple(m.name for m in section.mounts),
            width=section.width,
            height=section.height,
            K=np.repeat(k[None], len(section.mounts), axis=0),
            cam_to_vehicle=np.stack([mount_to_vehicle(m) for m in section.mounts]),
        )

    @property
    def count(self) -> int:
        """Number of cameras."""
        return len(self.names)

    @property
    def intrinsics(self) -> np.ndarray:
        """(Ncam, 3, 3) intrinsics, the name the observation and tensor layouts use for K."""
        return self.K

    @property
    def vehicle_to_cam(self) -> np.ndarray:
        """(Ncam, 4, 4) inverse extrinsics [R|t]: vehicle-frame points into camera frames."""
        return invert(self.cam_to_vehicle)

    def project(self, points_vehicle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) vehicle-frame points into every camera.

        Returns pixels (Ncam, N, 2) as continuous (u, v) image coordinates (see the module
        docstring for the pixel convention) and depth (Ncam, N), the camera-frame z. Points with
        depth <= 0 are behind the camera: their pixels are meaningless (inf or nan there).
        """
        pts = np.asarray(points_vehicle, dtype=np.float64)
        to_cam = self.vehicle_to_cam
        cam = np.einsum("cij,nj->cni", to_cam[:, :3, :3], pts) + to_cam[:, None, :3, 3]
        depth = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = np.einsum("cij,cnj->cni", self.K, cam)
            pixels = uvw[..., :2] / uvw[..., 2:3]
        return pixels, depth

    def pixel_rays(self) -> np.ndarray:
        """(Ncam, H, W, 3) camera-frame ray directions through pixel centres, scaled to z = 1."""
        cols = np.arange(self.width, dtype=np.float64) + 0.5
        rows = np.arange(self.height, dtype=np.float64) + 0.5
        out = np.empty((self.count, self.height, self.width, 3), dtype=np.float64)
        for i, k in enumerate(self.K):
            out[i, ..., 0] = ((cols - k[0, 2]) / k[0, 0])[None, :]
            out[i, ..., 1] = ((rows - k[1, 2]) / k[1, 1])[:, None]
            out[i, ..., 2] = 1.0
        return out
