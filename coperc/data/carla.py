"""Conversions between coperc's frames and OPV2V's CARLA conventions; nowhere else does this.

CARLA (and so OPV2V) is left-handed: x forward, y right, z up, angles in degrees, a pose written
[x, y, z, roll, yaw, pitch], pitch positive = nose up. coperc is right-handed (x forward, y left,
z up), radians. A CARLA point is the coperc point with y negated, so a transform between two
frames converts by conjugation with F = diag(1, -1, 1): T_coperc = F T_carla F. The rotation
matrix built from a CARLA pose is CARLA's own (`carla.Transform.get_matrix`, OpenCOOD's
`x_to_world`); conjugating it gives coperc yaw = -CARLA yaw, roll unchanged, and a right-handed
rotation about y-left (positive = nose down, as coperc's camera mounts) of -CARLA pitch: a camera
looking down by p degrees has CARLA pitch -p.

Cameras: coperc keeps OpenCV camera axes (x right, y down, z forward); a CARLA/UE4 camera looks
along its own x axis (x forward, y right, z up). `CV_TO_UE4` maps the first into the second.

BEV pictures: OPV2V's rasteriser (OpenCDA's map manager) draws with OpenCV, whose integer pixel
coordinates are pixel centres, at column = y_carla / r + W//2 and row = -x / r + H//2: forward up
and the vehicle's right on the right, as coperc's BevGrid, but cell (i, j) is centred at
x = (H//2 - i) r, y_coperc = (W//2 - j) r, half a cell forward and half a cell left of coperc's
(H/2 - i - 0.5) r, (W/2 - j - 0.5) r for even H and W. No picture is resampled: an OPV2V map is
exactly a coperc grid centred on a point half a cell forward and left of the vehicle, which
`opv2v_bev_to_vehicle` gives; the loader (coperc/data/opv2v.py) places real OPV2V samples in that
frame. Maps coperc writes keep coperc's layout (their yaml has a `bev_grid` key): OpenCOOD, which
assumes OPV2V's, places their content half a cell forward and left of where it is.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from coperc.geometry import invert

FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])

# Columns are the OpenCV axes written in UE4 camera axes: x right -> y, y down -> -z, z forward -> x.
CV_TO_UE4 = np.array(
    [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

KMH_PER_MPS = 3.6


def carla_matrix(pose: Sequence[float]) -> np.ndarray:
    """CARLA pose [x, y, z, roll, yaw, pitch] (metres, degrees) -> 4x4 frame-to-world, CARLA axes."""
    x, y, z, roll, yaw, pitch = (float(v) for v in pose)
    cy, sy = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    cr, sr = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    cp, sp = np.cos(np.radians(pitch)), np.sin(np.radians(pitch))
    return np.array([
        [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, x],
        [sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, y],
        [sp, -cp * sr, cp * cr, z],
        [0.0, 0.0, 0.0, 1.0],
    ])


def carla_pose(matrix: np.ndarray) -> list[float]:
    """Inverse of `carla_matrix`: 4x4 (CARLA axes) -> [x, y, z, roll, yaw, pitch], degrees.

    Yaw and roll are in (-180, 180]; pitch in [-90, 90] (unique away from +-90).
    """
    m = np.asarray(matrix, dtype=np.float64)
    pitch = np.degrees(np.arcsin(np.clip(m[2, 0], -1.0, 1.0)))
    yaw = np.degrees(np.arctan2(m[1, 0], m[0, 0]))
    roll = np.degrees(np.arctan2(-m[2, 1], m[2, 2]))
    return [float(m[0, 3]), float(m[1, 3]), float(m[2, 3]), float(roll), float(yaw), float(pitch)]


def flip_frame(transform: np.ndarray) -> np.ndarray:
    """Convert a 4x4 transform between CARLA and coperc axes (its own inverse): F T F."""
    return FLIP_Y @ np.asarray(transform, dtype=np.float64) @ FLIP_Y


def pose_from_carla(pose: Sequence[float]) -> np.ndarray:
    """CARLA pose of a vehicle or sensor -> its 4x4 body-to-world transform in coperc's frames."""
    return flip_frame(carla_matrix(pose))


def pose_to_carla(transform: np.ndarray) -> list[float]:
    """coperc body-to-world 4x4 -> CARLA pose [x, y, z, roll, yaw, pitch]."""
    return carla_pose(flip_frame(transform))


def camera_to_carla(cam_to_world: np.ndarray) -> list[float]:
    """OpenCV camera-to-world (coperc) -> the camera's CARLA `cords` [x, y, z, roll, yaw, pitch]."""
    ue4_to_world_carla = FLIP_Y @ np.asarray(cam_to_world, dtype=np.float64) @ CV_TO_UE4.T
    return carla_pose(ue4_to_world_carla)


def camera_from_carla(cords: Sequence[float]) -> np.ndarray:
    """A camera's CARLA `cords` -> OpenCV camera-to-world 4x4 in coperc's world frame."""
    return FLIP_Y @ carla_matrix(cords) @ CV_TO_UE4


def lidar_to_camera_carla(cords: Sequence[float], lidar_pose: Sequence[float]) -> np.ndarray:
    """OPV2V's camera `extrinsic`: LiDAR coordinates -> camera coordinates, both in CARLA/UE4 axes."""
    return invert(carla_matrix(cords)) @ carla_matrix(lidar_pose)


def opv2v_bev_to_vehicle(height: int, width: int, resolution: float) -> np.ndarray:
    """4x4 transform from the frame in which a real OPV2V BEV map of H x W cells of `resolution`
    metres is a coperc `BevGrid` (centred there, forward up) to the vehicle frame, coperc axes.

    OPV2V centres cell (i, j) at x = (H//2 - i) r, y = (W//2 - j) r; a BevGrid centred at (dx, dy)
    puts it at dx + (H/2 - i - 0.5) r, dy + (W/2 - j - 0.5) r; so dx = (H//2 - H/2 + 0.5) r,
    dy = (W//2 - W/2 + 0.5) r: half a cell forward and left for OPV2V's even 256 x 256 maps.
    """
    out = np.eye(4)
    out[0, 3] = (height // 2 - height / 2.0 + 0.5) * float(resolution)
    out[1, 3] = (width // 2 - width / 2.0 + 0.5) * float(resolution)
    return out


def kmh_from_mps(speed: float) -> float:
    """m/s (coperc) -> km/h (OPV2V `ego_speed` and vehicles' `speed`)."""
    return float(speed) * KMH_PER_MPS


def mps_from_kmh(speed: float) -> float:
    """km/h (OPV2V) -> m/s (coperc)."""
    return float(speed) / KMH_PER_MPS
