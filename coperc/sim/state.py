"""World frames as bus messages: UTF-8 JSON, validated on the way in, never pickled.

The world agent publishes one message per frame; vehicle agents render their cameras from it
and the ego computes its ground truth from it. The road geometry travels with every frame (a
few tens of kB) so that an agent joining late, or a third-party reader, needs nothing else.
Floats keep full precision (JSON repr round-trips a float64 exactly), so a decoded frame
renders the same pixels as the original.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from coperc.errors import CopercError
from coperc.sim.road import LaneLine, LineKind, RoadGeometry
from coperc.sim.world import Appearance, Box, VehicleState, WorldFrame

FORMAT = "coperc.world/1"
MAX_STATE_BYTES = 16 * 1024 * 1024
MAX_INDEX = 0xFFFFFFFF  # frame and episode indices fit the wire header's u32 frame field


class StateError(CopercError, ValueError):
    """A world-state message that is not valid JSON of the expected form."""


def _box(b: Box) -> list[float]:
    return [b.x, b.y, b.yaw, b.length, b.width, b.height]


def encode_frame(frame: WorldFrame) -> bytes:
    """One WorldFrame as the bytes the world agent publishes."""
    doc = {
        "format": FORMAT, "index": frame.index, "time": frame.time, "episode": frame.episode,
        "cav_ids": list(frame.cav_ids),
        "vehicles": [[v.vehicle_id, *_box(v), v.speed, *v.colour] for v in frame.vehicles],
        "occluders": [_box(b) for b in frame.occluders],
        "appearance": {"lighting": frame.appearance.lighting, "rain": frame.appearance.rain},
        "road": {"drivable": [p.tolist() for p in frame.road.drivable],
                 "lane_lines": [{"kind": int(line.kind), "points": line.points.tolist()}
                                for line in frame.road.lane_lines]},
    }
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


def _numbers(value: Any, length: int, where: str) -> list[float]:
    if not isinstance(value, list) or len(value) != length or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise StateError(f"world state: {where}: expected {length} finite numbers")
    return [float(v) for v in value]


def _points(value: Any, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) < 2:
        raise StateError(f"world state: {where}: expected a list of at least 2 (x, y) points")
    return np.array([_numbers(p, 2, where) for p in value], dtype=np.float64)


def _require(doc: dict, key: str, kind: type | tuple[type, ...]) -> Any:
    if key not in doc or not isinstance(doc[key], kind) or isinstance(doc[key], bool):
        raise StateError(f"world state: '{key}' missing or not {getattr(kind, '__name__', kind)}")
    return doc[key]


def _count(doc: dict, key: str) -> int:
    value = _require(doc, key, int)
    if not 0 <= value <= MAX_INDEX:
        raise StateError(f"world state: '{key}' is {value}, expected 0 to {MAX_INDEX}")
    return value


def decode_frame(data: bytes | bytearray | memoryview) -> WorldFrame:
    """Parse and validate a world-state message; anything wrong with it, however it is built
    (deep nesting, huge integers, NaN, wrong types), raises StateError naming it, nothing else."""
    if len(data) > MAX_STATE_BYTES:
        raise StateError(f"world state: {len(data)} bytes, cap {MAX_STATE_BYTES}")
    try:
        doc = json.loads(bytes(data))
    except RecursionError:
        # A few kB of "[" nest deeper than the parser's stack; a world state nests 5 deep.
        raise StateError("world state: JSON nested too deeply") from None
    except ValueError as err:  # JSONDecodeError, UnicodeDecodeError, an integer of > 4300 digits
        raise StateError(f"world state: not JSON ({err})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise StateError(f"world state: expected format {FORMAT!r}")
    vehicles = []
    for k, row in enumerate(_require(doc, "vehicles", list)):
        nums = _numbers(row, 11, f"vehicles[{k}]")
        vehicles.append(VehicleState(*nums[1:7], vehicle_id=int(nums[0]), speed=nums[7],
                                     colour=tuple(int(c) for c in nums[8:11])))
    ids = {v.vehicle_id for v in vehicles}
    cav_ids = tuple(int(c) for c in _require(doc, "cav_ids", list) if isinstance(c, int))
    if len(cav_ids) != len(doc["cav_ids"]) or not set(cav_ids) <= ids:
        raise StateError("world state: cav_ids must be ids of listed vehicles")
    road = _require(doc, "road", dict)
    lines = []
    for k, line in enumerate(_require(road, "lane_lines", list)):
        kind = line.get("kind") if isinstance(line, dict) else None
        if not isinstance(kind, int) or isinstance(kind, bool) or kind not in {int(v) for v in LineKind}:
            raise StateError(f"world state: road.lane_lines[{k}]: bad kind")
        lines.append(LaneLine(_points(line.get("points"), f"road.lane_lines[{k}]"), LineKind(line["kind"])))
    drivable = tuple(_points(p, f"road.drivable[{k}]") for k, p in enumerate(_require(road, "drivable", list)))
    appearance = _require(doc, "appearance", dict)
    lighting = appearance.get("lighting")
    if lighting not in ("day", "dusk", "night"):
        raise StateError(f"world state: appearance.lighting {lighting!r}")
    index, episode = _count(doc, "index"), _count(doc, "episode")
    when = _numbers([_require(doc, "time", (int, float))], 1, "time")[0]
    return WorldFrame(
        index=index, time=when, episode=episode, vehicles=tuple(vehicles), cav_ids=cav_ids,
        road=RoadGeometry(drivable, tuple(lines)),
        occluders=tuple(Box(*_numbers(b, 6, f"occluders[{k}]"))
                        for k, b in enumerate(_require(doc, "occluders", list))),
        appearance=Appearance(lighting=lighting, rain=_numbers([appearance.get("rain")], 1, "appearance.rain")[0]),
    )
