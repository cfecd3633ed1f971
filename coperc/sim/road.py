"""Static road geometry, read once from highway-env's lane network into coperc's world frame.

Each lane becomes a drivable polygon (its two boundaries joined) and up to two lane-boundary
polylines carrying highway-env's line type. Straight lanes keep their two end points (highway
lanes are 10 km long); curved ones are sampled finely enough for a 0.1 m ground texture.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from coperc.geometry import flip_y

CURVE_STEP_M = 0.5

# highway-env draws stripes STRIPE_LENGTH long every STRIPE_SPACING metres (graphics.py).
STRIPE_LENGTH_M = 3.0
STRIPE_PERIOD_M = 4.33


class LineKind(IntEnum):
    """highway-env's LineType values."""

    NONE = 0
    STRIPED = 1
    CONTINUOUS = 2
    CONTINUOUS_LINE = 3


@dataclass(frozen=True)
class LaneLine:
    """A lane boundary: a world-frame polyline (M, 2) and how it is painted."""

    points: np.ndarray
    kind: LineKind

    def painted_segments(self) -> list[np.ndarray]:
        """The polylines actually painted on the asphalt: all of it, or its dashes."""
        if self.kind != LineKind.STRIPED:
            return [self.points]
        steps = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(steps)])
        dashes = []
        for start in np.arange(0.0, arc[-1], STRIPE_PERIOD_M):
            end = min(start + STRIPE_LENGTH_M, arc[-1])
            inner = (arc > start) & (arc < end)
            s = np.concatenate([[start], arc[inner], [end]])
            dashes.append(np.stack([np.interp(s, arc, self.points[:, k]) for k in range(2)], axis=1))
        return dashes


@dataclass(frozen=True)
class RoadGeometry:
    """Drivable-area polygons and lane-boundary polylines, world frame (metres)."""

    drivable: tuple[np.ndarray, ...]
    lane_lines: tuple[LaneLine, ...]

    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) over all drivable polygons."""
        pts = np.concatenate(self.drivable, axis=0)
        return (float(pts[:, 0].min()), float(pts[:, 1].min()),
                float(pts[:, 0].max()), float(pts[:, 1].max()))


def _lane_stations(lane) -> np.ndarray:
    from highway_env.road.lane import StraightLane

    if isinstance(lane, StraightLane):
        return np.array([0.0, lane.length])
    count = max(2, int(np.ceil(lane.length / CURVE_STEP_M)) + 1)
    return np.linspace(0.0, lane.length, count)


def road_geometry(road) -> RoadGeometry:
    """Extract drivable polygons and lane lines from a highway-env `Road`."""
    drivable, lines = [], []
    for _, to_lanes in road.network.graph.items():
        for _, lanes in to_lanes.items():
            for lane in lanes:
                stations = _lane_stations(lane)
                sides = []
                for side in (0, 1):  # highway-env: line_types[0] at lateral -w/2, [1] at +w/2
                    pts = np.array([lane.position(s, (side - 0.5) * lane.width_at(s)) for s in stations])
                    sides.append(flip_y(pts))
                    kind = LineKind(int(lane.line_types[side]))
                    if kind != LineKind.NONE:
                        lines.append(LaneLine(sides[-1], kind))
                drivable.append(np.concatenate([sides[0], sides[1][::-1]], axis=0))
    return RoadGeometry(tuple(drivable), tuple(lines))
