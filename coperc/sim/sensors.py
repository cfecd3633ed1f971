"""What one connected vehicle senses at one frame: its camera images and its BEV ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coperc.config import Scenario
from coperc.geometry import BevGrid
from coperc.sim.bev import bev_ground_truth, rasterise_boxes
from coperc.sim.camera import CameraRig
from coperc.sim.render import Renderer
from coperc.sim.world import WorldFrame


@dataclass(frozen=True)
class CavObservation:
    """One CAV at one frame, in its own vehicle frame.

    images: (Ncam, H, W, 3) uint8 RGB.
    intrinsics: (Ncam, 3, 3) pixels.  cam_to_vehicle: (Ncam, 4, 4), OpenCV camera axes.
    pose: (4, 4) vehicle-to-world at capture.
    bev: (3, Hb, Wb) bool in the class order of docs/conventions.md (vehicle, drivable area, lane).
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


# A vehicle counts as seen by a camera when at least this many of its pixels are visible:
# one or two pixels are noise a perception model cannot be expected to use.
MIN_VISIBLE_PIXELS = 4


class Sensors:
    """Renders every CAV's cameras and computes its BEV ground truth for a world frame."""

    def __init__(self, scenario: Scenario):
        self.rig = CameraRig.from_config(scenario.cameras)
        self.grid = BevGrid(scenario.bev.cells, scenario.bev.cells, scenario.bev.resolution)
        self.renderer = Renderer(self.rig, scenario.cameras.max_distance, scenario.seed)

    def observe(self, frame: WorldFrame) -> dict[int, CavObservation]:
        """One CavObservation per CAV, keyed by vehicle id, in `frame.cav_ids` order."""
        views = {cav: self.renderer.render(frame, cav) for cav in frame.cav_ids}
        seen = {}
        for cav, view in views.items():
            ids, counts = np.unique(view.vehicle_ids[view.vehicle_ids >= 0], return_counts=True)
            seen[cav] = frozenset(int(i) for i in ids[counts >= MIN_VISIBLE_PIXELS])
        seen_by_any = frozenset().union(*seen.values())
        out = {}
        for cav in frame.cav_ids:
            me = frame.vehicle(cav)
            pose = me.pose()
            others = [v for v in frame.vehicles if v.vehicle_id != cav]
            out[cav] = CavObservation(
                vehicle_id=cav, frame=frame.index, time=frame.time, speed=me.speed, pose=pose,
                images=views[cav].images, intrinsics=self.rig.intrinsics,
                cam_to_vehicle=self.rig.cam_to_vehicle, camera_names=self.rig.names, grid=self.grid,
                bev=bev_ground_truth(frame.road, others, pose, self.grid),
                visibility=rasterise_boxes([v for v in others if v.vehicle_id in seen[cav]], pose, self.grid),
                visibility_corp=rasterise_boxes([v for v in others if v.vehicle_id in seen_by_any], pose, self.grid),
                seen_ids=seen[cav],
            )
        return out
