"""What one connected vehicle senses at one frame: its camera images and its BEV ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coperc.geometry import BevGrid


@dataclass(frozen=True)
class CavObservation:
    """One CAV at one frame, in its own vehicle frame.

    images: (Ncam, H, W, 3) uint8 RGB.
    intrinsics: (Ncam, 3, 3) pixels.  cam_to_vehicle: (Ncam, 4, 4), OpenCV camera axes.
    pose: (4, 4) vehicle-to-world at capture.
    bev: (3, Hb, Wb) bool in DESIGN.md class order (vehicle, drivable area, lane).
    visibility: (Hb, Wb) bool, footprints of the vehicles this CAV's cameras see.
    visibility_corp: (Hb, Wb) bool, footprints of the vehicles any CAV sees.
    """

    vehicle_id: int
    frame: int
    time: float
    speed: float
    pose: np.ndarray
    images: np.ndarray
    intrinsics: np.ndarray
    cam_to_vehicle: np.ndarray
    camera_names: tuple[str, ...]
    grid: BevGrid
    bev: np.ndarray
    visibility: np.ndarray
    visibility_corp: np.ndarray
    seen_ids: frozenset[int]
