"""Frames, poses and the BEV grid.

coperc's world frame is right-handed, metres, z up. highway-env draws its plane with y
pointing down, so a highway-env position (x_hw, y_hw) with heading h_hw is the coperc pose
(x_hw, -y_hw) with yaw -h_hw. Vehicle frame: x forward, y left, z up. Camera frame: OpenCV
(x right, y down, z forward). Every transform here is a 4x4 homogeneous matrix in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def pose_matrix(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """Return the 4x4 transform from a frame at (x, y, z) rotated by yaw about z to its parent."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array(
        [[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]], dtype=np.float64
    )


def rotation_xyz(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """3x3 rotation R = Rz(yaw) Ry(pitch) Rx(roll), angles in radians (right-handed)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]], dtype=np.float64)
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]], dtype=np.float64)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]], dtype=np.float64)
    return rz @ ry @ rx


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (or a batch of them, shape (..., 4, 4))."""
    rot = transform[..., :3, :3]
    trans = transform[..., :3, 3:]
    out = np.zeros_like(transform)
    rot_t = np.swapaxes(rot, -1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3:] = -rot_t @ trans
    out[..., 3, 3] = 1.0
    return out


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 2) or (N, 3) points; 2-D points are taken at z = 0."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[-1] == 2:
        return pts @ transform[:2, :2].T + transform[:2, 3]
    return pts @ transform[:3, :3].T + transform[:3, 3]


def yaw_of(transform: np.ndarray) -> float:
    """Yaw (radians) of the rotation part of a 4x4 transform."""
    return float(np.arctan2(transform[1, 0], transform[0, 0]))


def wrap_angle(angle: float | np.ndarray) -> float | np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


# --- highway-env and CARLA (OPV2V) conventions -------------------------------------------

def from_highway(x_hw: float, y_hw: float, heading_hw: float) -> tuple[float, float, float]:
    """highway-env (x, y-down, heading) -> coperc world (x, y, yaw)."""
    return float(x_hw), float(-y_hw), float(wrap_angle(-heading_hw))


def flip_y(points: np.ndarray) -> np.ndarray:
    """highway-env plane points <-> coperc world points, (N, 2): the y flip is its own inverse."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., 1] *= -1.0
    return out


@dataclass(frozen=True)
class BevGrid:
    """An H x W grid of `resolution`-metre cells centred on a vehicle, forward up.

    Cell (i, j) has its centre at x = (H/2 - i - 0.5) r, y = (W/2 - j - 0.5) r in the
    vehicle frame (x forward, y left), so image right is the vehicle's right.
    """

    height: int
    width: int
    resolution: float

    @property
    def extent(self) -> tuple[float, float]:
        """Half sizes (forward, lateral) of the covered area in metres."""
        return self.height * self.resolution / 2.0, self.width * self.resolution / 2.0

    def cell_centres(self) -> np.ndarray:
        """(H, W, 2) vehicle-frame (x, y) of every cell centre."""
        i = np.arange(self.height, dtype=np.float64)[:, None]
        j = np.arange(self.width, dtype=np.float64)[None, :]
        x = (self.height / 2.0 - i - 0.5) * self.resolution
        y = (self.width / 2.0 - j - 0.5) * self.resolution
        return np.stack(np.broadcast_arrays(x, y), axis=-1)

    def to_pixels(self, points: np.ndarray) -> np.ndarray:
        """Vehicle-frame (N, 2) points -> continuous (col, row) pixel coordinates.

        Integer pixel coordinates are cell centres, as OpenCV's drawing functions expect.
        """
        pts = np.asarray(points, dtype=np.float64)
        col = self.width / 2.0 - pts[..., 1] / self.resolution - 0.5
        row = self.height / 2.0 - pts[..., 0] / self.resolution - 0.5
        return np.stack([col, row], axis=-1)

    def from_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Inverse of `to_pixels`: (N, 2) (col, row) -> vehicle-frame (x, y)."""
        px = np.asarray(pixels, dtype=np.float64)
        x = (self.height / 2.0 - px[..., 1] - 0.5) * self.resolution
        y = (self.width / 2.0 - px[..., 0] - 0.5) * self.resolution
        return np.stack([x, y], axis=-1)
