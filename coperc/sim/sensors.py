"""What one connected vehicle senses at one frame: its camera images and its BEV ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coperc.config import Scenario
from coperc.geometry import BevGrid
from coperc.sim.bev import bev_ground_truth, rasterise_boxes
from coperc.sim.camera import CameraRig
from coperc.sim.render import LANE, OTHER, ROAD, Renderer, RenderedViews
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
    depth: (Ncam, H, W) float32, camera-frame z of what each pixel sees (metres; 0: nothing in range).
    pixel_labels: (Ncam, H, W) uint8, what each pixel sees, an index into render.PIXEL_CLASSES
    (other, road, lane, vehicle, building); `pixel_labels_for` says how lane pixels are found.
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
    depth: np.ndarray
    pixel_labels: np.ndarray


# A vehicle counts as seen by a camera when at least this many of its pixels are visible:
# one or two pixels are noise a perception model cannot be expected to use.
MIN_VISIBLE_PIXELS = 4


class Sensors:
    """Renders every CAV's cameras and computes its BEV ground truth for a world frame."""

    def __init__(self, scenario: Scenario):
        self.rig = CameraRig.from_config(scenario.cameras)
        self.grid = BevGrid(scenario.bev.cells, scenario.bev.cells, scenario.bev.resolution)
        self.renderer = Renderer(self.rig, scenario.cameras.max_distance, scenario.seed)
        self._rays = self.rig.pixel_rays()   # (Ncam, H, W, 3) camera-frame rays scaled to z = 1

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
            bev = bev_ground_truth(frame.road, others, pose, self.grid)
            out[cav] = CavObservation(
                vehicle_id=cav, frame=frame.index, time=frame.time, speed=me.speed, pose=pose,
                images=views[cav].images, intrinsics=self.rig.intrinsics,
                cam_to_vehicle=self.rig.cam_to_vehicle, camera_names=self.rig.names, grid=self.grid,
                bev=bev,
                visibility=rasterise_boxes([v for v in others if v.vehicle_id in seen[cav]], pose, self.grid),
                visibility_corp=rasterise_boxes([v for v in others if v.vehicle_id in seen_by_any], pose, self.grid),
                seen_ids=seen[cav],
                depth=views[cav].depth,
                pixel_labels=self.pixel_labels_for(views[cav], bev[2]),
            )
        return out

    def pixel_labels_for(self, view: RenderedViews, lane: np.ndarray) -> np.ndarray:
        """The renderer's per-pixel surface, with ground pixels whose ground point lies in a lane cell
        of the BEV ground truth (`lane`, (Hb, Wb) bool) marked LANE: the image-space label agrees with
        the BEV target by construction (a lane cell is one grid cell wide, wider than the paint)."""
        labels = view.surface.copy()
        ground = (labels == ROAD) | (labels == OTHER)
        ground &= view.depth > 0
        cam, row, col = np.nonzero(ground)
        rays = self._rays[cam, row, col] * view.depth[cam, row, col, None]            # camera frame
        to_vehicle = self.rig.cam_to_vehicle[cam]
        points = np.einsum("nij,nj->ni", to_vehicle[:, :3, :3], rays) + to_vehicle[:, :3, 3]
        cells = np.floor(self.grid.to_pixels(points[:, :2]) + 0.5).astype(np.int64)  # (col, row), nearest cell
        inside = ((cells[:, 0] >= 0) & (cells[:, 0] < self.grid.width)
                  & (cells[:, 1] >= 0) & (cells[:, 1] < self.grid.height))
        on_lane = np.zeros(len(cam), dtype=bool)
        on_lane[inside] = lane[cells[inside, 1], cells[inside, 0]]
        labels[cam[on_lane], row[on_lane], col[on_lane]] = LANE
        return labels
