"""BEV ground truth on a vehicle-centred grid (docs/conventions.md): vehicles, drivable area, lanes.

Vehicles are rasterised exactly: a cell is set when its centre lies inside the footprint, so
a rasterised vehicle matches a brute-force point-in-polygon test of highway-env's own
`vehicle.polygon()`. The drivable area and lane lines are drawn with OpenCV at sub-cell
precision (they are large or one cell thin, where the centre rule has no meaning).
"""

from __future__ import annotations

from typing import Iterable

import cv2
import numpy as np

from coperc.geometry import BevGrid, invert, transform_points
from coperc.sim.road import LineKind, RoadGeometry
from coperc.sim.world import Box

VEHICLE, DRIVABLE, LANE = 0, 1, 2
CLASS_NAMES = ("vehicle", "drivable", "lane")
_SHIFT = 4  # OpenCV fixed-point bits: coordinates are drawn at 1/16 cell precision


def fill_convex_by_centres(mask: np.ndarray, polygon_px: np.ndarray) -> None:
    """Set every cell of `mask` whose centre lies inside the convex polygon (K, 2) of (col, row).

    Works for either winding order; cells on an edge count as inside.
    """
    h, w = mask.shape
    c0 = max(int(np.floor(polygon_px[:, 0].min())), 0)
    c1 = min(int(np.ceil(polygon_px[:, 0].max())), w - 1)
    r0 = max(int(np.floor(polygon_px[:, 1].min())), 0)
    r1 = min(int(np.ceil(polygon_px[:, 1].max())), h - 1)
    if c0 > c1 or r0 > r1:
        return
    cols, rows = np.meshgrid(np.arange(c0, c1 + 1), np.arange(r0, r1 + 1))
    start = polygon_px
    edge = np.roll(polygon_px, -1, axis=0) - start
    # Cross product sign of each edge against each cell centre: all the same sign => inside.
    cross = (edge[:, 0, None, None] * (rows[None] - start[:, 1, None, None])
             - edge[:, 1, None, None] * (cols[None] - start[:, 0, None, None]))
    inside = np.all(cross >= -1e-9, axis=0) | np.all(cross <= 1e-9, axis=0)
    mask[r0:r1 + 1, c0:c1 + 1] |= inside


def _to_grid_px(world_to_vehicle: np.ndarray, grid: BevGrid, points: np.ndarray) -> np.ndarray:
    return grid.to_pixels(transform_points(world_to_vehicle, points))


def rasterise_boxes(boxes: Iterable[Box], vehicle_pose: np.ndarray, grid: BevGrid) -> np.ndarray:
    """(H, W) bool: footprints of `boxes` (world frame) in the grid of a vehicle at `vehicle_pose`."""
    mask = np.zeros((grid.height, grid.width), dtype=bool)
    world_to_vehicle = invert(vehicle_pose)
    reach = np.hypot(*grid.extent) + 10.0
    for box in boxes:
        centre = transform_points(world_to_vehicle, np.array([[box.x, box.y]]))[0]
        if np.hypot(*centre) > reach:
            continue
        fill_convex_by_centres(mask, _to_grid_px(world_to_vehicle, grid, box.footprint()))
    return mask


def rasterise_road(road: RoadGeometry, vehicle_pose: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """(drivable, lane) (H, W) bool masks of the road around a vehicle at `vehicle_pose`."""
    world_to_vehicle = invert(vehicle_pose)
    scale = float(1 << _SHIFT)
    drivable = np.zeros((grid.height, grid.width), dtype=np.uint8)
    polygons = [np.round(_to_grid_px(world_to_vehicle, grid, p) * scale).astype(np.int32)
                for p in road.drivable]
    for poly in polygons:  # one call per lane: fillPoly's even-odd rule would cut overlaps
        cv2.fillPoly(drivable, [poly], 1, lineType=cv2.LINE_8, shift=_SHIFT)
    lane = np.zeros_like(drivable)
    lines = [np.round(_to_grid_px(world_to_vehicle, grid, line.points) * scale).astype(np.int32)
             for line in road.lane_lines if line.kind != LineKind.NONE]
    cv2.polylines(lane, lines, isClosed=False, color=1, thickness=1, lineType=cv2.LINE_8, shift=_SHIFT)
    return drivable.astype(bool), lane.astype(bool)


def bev_ground_truth(road: RoadGeometry, vehicles: Iterable[Box], vehicle_pose: np.ndarray,
                     grid: BevGrid) -> np.ndarray:
    """(3, H, W) bool ground truth in class order (vehicle, drivable, lane)."""
    drivable, lane = rasterise_road(road, vehicle_pose, grid)
    return np.stack([rasterise_boxes(vehicles, vehicle_pose, grid), drivable, lane])
