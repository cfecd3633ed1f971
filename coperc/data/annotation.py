"""OPV2V yaml annotations both ways: a CAV's observation to a document, a yaml file to coperc's frames.

A document keeps OPV2V's conventions (CARLA left-handed frame, degrees, km/h); coperc/data/carla.py
converts. A missing key or a malformed number raises `DatasetError` naming the file and the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from coperc.data.carla import (
    camera_from_carla,
    camera_to_carla,
    kmh_from_mps,
    lidar_to_camera_carla,
    mps_from_kmh,
    opv2v_bev_to_vehicle,
    pose_from_carla,
    pose_to_carla,
)
from coperc.data.errors import file_error
from coperc.data.layout import LIDAR_HEIGHT_M, OPV2V_GRID
from coperc.geometry import BevGrid, invert, pose_matrix, yaw_of

if TYPE_CHECKING:  # the loader reads annotations: it must not pull in the simulator and its renderer
    from coperc.sim.sensors import CavObservation
    from coperc.sim.world import WorldFrame

_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml: real OPV2V files are long


# --- coperc to OPV2V ---------------------------------------------------------------------------

def _matrix(m: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(m, dtype=np.float64)]


def opv2v_annotation(obs: CavObservation, frame: WorldFrame, comm_range_m: float) -> dict[str, Any]:
    """The OPV2V yaml document of one CAV at one frame (plain Python types, CARLA conventions).

    `vehicles` holds every vehicle of the frame within `comm_range_m` of this CAV, except itself.
    """
    lidar_pose = pose_to_carla(obs.pose @ pose_matrix(0.0, 0.0, 0.0, z=LIDAR_HEIGHT_M))
    doc: dict[str, Any] = {}
    for i in range(len(obs.camera_names)):
        cords = camera_to_carla(obs.pose @ obs.cam_to_vehicle[i])
        doc[f"camera{i}"] = {
            "cords": cords,
            "extrinsic": _matrix(lidar_to_camera_carla(cords, lidar_pose)),
            "intrinsic": _matrix(obs.intrinsics[i]),
        }
    ego_pos = pose_to_carla(obs.pose)
    doc["ego_speed"] = kmh_from_mps(obs.speed)
    doc["lidar_pose"] = lidar_pose
    doc["predicted_ego_pos"] = list(ego_pos)
    doc["true_ego_pos"] = ego_pos
    ex, ey = float(obs.pose[0, 3]), float(obs.pose[1, 3])
    vehicles = {}
    for v in frame.vehicles:
        if v.vehicle_id == obs.vehicle_id or math.hypot(v.x - ex, v.y - ey) > comm_range_m:
            continue
        pose = pose_to_carla(v.pose())
        vehicles[int(v.vehicle_id)] = {
            "angle": pose[3:],
            # The box centre sits half a height above `location`, which is on the ground.
            "center": [0.0, 0.0, float(v.height) / 2.0],
            "extent": [float(v.length) / 2.0, float(v.width) / 2.0, float(v.height) / 2.0],
            "location": pose[:3],
            "speed": kmh_from_mps(v.speed),
        }
    doc["vehicles"] = vehicles
    doc["bev_grid"] = {"cells": [int(obs.grid.height), int(obs.grid.width)],
                       "resolution": float(obs.grid.resolution)}
    # Not OPV2V's: the episode's lighting and rain, so that scores can be split by weather.
    doc["appearance"] = {"lighting": frame.appearance.lighting, "rain": float(frame.appearance.rain)}
    return doc


# --- OPV2V to coperc ---------------------------------------------------------------------------

@dataclass(frozen=True)
class VehicleBox:
    """A vehicle listed in an annotation: box-centre-to-world 4x4 (coperc), half sizes, m/s."""

    pose: np.ndarray
    extent: np.ndarray
    speed: float


@dataclass(frozen=True)
class Opv2vAnnotation:
    """One OPV2V yaml in coperc's frames.

    pose: (4, 4) vehicle-to-world.  intrinsics: (Ncam, 3, 3).  cam_to_vehicle: (Ncam, 4, 4),
    OpenCV camera axes.  lidar_to_vehicle: (4, 4).  speed: m/s.  vehicles: id -> VehicleBox.
    bev_to_vehicle: (4, 4) from the frame the BEV maps are a `BevGrid` of (centred there) to the
    vehicle frame: identity for coperc's files, half a cell forward and left for real OPV2V's
    (`carla.opv2v_bev_to_vehicle`).
    """

    path: Path
    pose: np.ndarray
    speed: float
    intrinsics: np.ndarray
    cam_to_vehicle: np.ndarray
    lidar_to_vehicle: np.ndarray
    grid: BevGrid
    vehicles: dict[int, VehicleBox]
    bev_to_vehicle: np.ndarray = field(default_factory=lambda: np.eye(4))
    weather: str | None = None   # "day, dry", "night, rain", ... where the file says (`weather_label`)

    @property
    def bev_pose(self) -> np.ndarray:
        """(4, 4) BEV-frame-to-world: `pose` moved to the centre of the BEV grid."""
        return self.pose @ self.bev_to_vehicle


def _lookup(doc: dict, key: str, path: Path) -> Any:
    value: Any = doc
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            raise file_error(path, f"missing key '{key}'")
        value = value[part]
    return value


def _numbers(value: Any, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    try:
        # float64 conversion also reads '1e-05', which YAML 1.1 loaders return as a string.
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise file_error(path, f"'{key}': expected numbers of shape {shape}, got {value!r}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise file_error(path, f"'{key}': expected finite numbers of shape {shape}, got {value!r}")
    return arr


def _grid(doc: dict, path: Path) -> BevGrid:
    if "bev_grid" not in doc:
        return OPV2V_GRID
    cells = _numbers(_lookup(doc, "bev_grid.cells", path), "bev_grid.cells", (2,), path)
    res = float(_numbers(_lookup(doc, "bev_grid.resolution", path), "bev_grid.resolution", (), path))
    if np.any(cells < 1) or np.any(cells != np.round(cells)) or res <= 0:
        raise file_error(path, f"'bev_grid': expected positive integer cells and resolution, "
                               f"got {doc['bev_grid']!r}")
    return BevGrid(int(cells[0]), int(cells[1]), res)


def _vehicles(doc: dict, path: Path) -> dict[int, VehicleBox]:
    raw = _lookup(doc, "vehicles", path)
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise file_error(path, f"'vehicles': expected a mapping, got {type(raw).__name__}")
    out = {}
    for vid, entry in raw.items():
        try:
            vehicle_id = int(vid)
        except (TypeError, ValueError):
            raise file_error(path, f"'vehicles': id {vid!r} is not an integer") from None
        if not isinstance(entry, dict):
            raise file_error(path, f"'vehicles.{vid}': expected a mapping")
        num = {}
        for name, shape in (("location", (3,)), ("center", (3,)), ("angle", (3,)),
                            ("extent", (3,)), ("speed", ())):
            if name not in entry:
                raise file_error(path, f"missing key 'vehicles.{vid}.{name}'")
            num[name] = _numbers(entry[name], f"vehicles.{vid}.{name}", shape, path)
        # OpenCOOD adds `center` to `location` in world axes to get the box centre.
        centre = num["location"] + num["center"]
        out[vehicle_id] = VehicleBox(pose=pose_from_carla([*centre, *num["angle"]]),
                                     extent=num["extent"], speed=mps_from_kmh(num["speed"]))
    return out


def weather_label(lighting: str, rain: float) -> str:
    """How scores are split by weather: the lighting, and whether it rains ("dusk, rain")."""
    return f"{lighting}, {'rain' if rain > 0 else 'dry'}"


def _weather(doc: dict, path: Path) -> str | None:
    if "appearance" not in doc:   # real OPV2V's files and datasets written before coperc recorded it
        return None
    lighting = _lookup(doc, "appearance.lighting", path)
    if not isinstance(lighting, str):
        raise file_error(path, f"'appearance.lighting': expected a name, got {lighting!r}")
    rain = float(_numbers(_lookup(doc, "appearance.rain", path), "appearance.rain", (), path))
    return weather_label(lighting, rain)


def read_annotation(path: str | Path) -> Opv2vAnnotation:
    """Parse one OPV2V yaml (coperc-written or real) into coperc's frames; DatasetError if bad."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise file_error(path, "missing file") from None
    except UnicodeDecodeError:
        raise file_error(path, "not a UTF-8 text file") from None
    except OSError as exc:
        raise file_error(path, f"cannot read: {exc.strerror}") from None
    try:
        doc = yaml.load(text, Loader=_YAML_LOADER)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise file_error(path, f"malformed YAML{at}: {getattr(exc, 'problem', None) or exc}") from None
    if not isinstance(doc, dict):
        raise file_error(path, "expected a YAML mapping")
    pose = pose_from_carla(_numbers(_lookup(doc, "true_ego_pos", path), "true_ego_pos", (6,), path))
    lidar = _numbers(_lookup(doc, "lidar_pose", path), "lidar_pose", (6,), path)
    count = 0
    while f"camera{count}" in doc:
        count += 1
    if count == 0:
        raise file_error(path, "missing key 'camera0'")
    world_to_vehicle = invert(pose)
    intrinsics, cam_to_vehicle = [], []
    for i in range(count):
        key = f"camera{i}"
        cords = _numbers(_lookup(doc, f"{key}.cords", path), f"{key}.cords", (6,), path)
        intrinsics.append(_numbers(_lookup(doc, f"{key}.intrinsic", path), f"{key}.intrinsic", (3, 3), path))
        cam_to_vehicle.append(world_to_vehicle @ camera_from_carla(cords))
    speed = _numbers(_lookup(doc, "ego_speed", path), "ego_speed", (), path)
    grid = _grid(doc, path)
    # Without `bev_grid` the maps are real OPV2V's, drawn with cell centres half a cell from coperc's.
    bev_to_vehicle = (np.eye(4) if "bev_grid" in doc
                      else opv2v_bev_to_vehicle(grid.height, grid.width, grid.resolution))
    return Opv2vAnnotation(
        path=path, pose=pose, speed=mps_from_kmh(float(speed)), intrinsics=np.stack(intrinsics),
        cam_to_vehicle=np.stack(cam_to_vehicle), lidar_to_vehicle=world_to_vehicle @ pose_from_carla(lidar),
        grid=grid, vehicles=_vehicles(doc, path), bev_to_vehicle=bev_to_vehicle, weather=_weather(doc, path))


def vehicles_in_ego_frame(annotation: Opv2vAnnotation) -> dict[int, tuple[float, float, float]]:
    """Vehicle id -> (x, y, yaw) of its box centre in the annotating CAV's vehicle frame (not the
    BEV frame: for real OPV2V, subtract `bev_to_vehicle`'s half cell to place them on its maps)."""
    to_ego = invert(annotation.pose)
    out = {}
    for vid, box in annotation.vehicles.items():
        rel = to_ego @ box.pose
        out[vid] = (float(rel[0, 3]), float(rel[1, 3]), yaw_of(rel))
    return out
