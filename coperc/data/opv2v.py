"""The OPV2V camera-track layout: a writer for coperc's simulation and a loader for it and real OPV2V.

Layout, one folder per connected vehicle (CAV):

    <root>/<split>/<scenario>/data_protocol.yaml
    <root>/<split>/<scenario>/<cav_id>/<ts>.yaml             poses, cameras, nearby vehicles
    <root>/<split>/<scenario>/<cav_id>/<ts>_camera<i>.png    RGB images
    <root>/<split>/<scenario>/<cav_id>/<ts>_bev_{dynamic,static,lane,visibility,visibility_corp}.png

Files keep OPV2V's own conventions (CARLA left-handed frame, degrees, km/h; coperc/data/carla.py
converts). coperc adds one key real loaders ignore, `bev_grid: {cells: [H, W], resolution: r}`;
a file without it (real OPV2V) is read as OPV2V's 256 x 256 grid at 0.390625 m, whose cells are
centred half a cell from coperc's (see `Opv2vDataset` and coperc/data/carla.py).

As OpenCOOD/CoBEVT need (they index every CAV by the first CAV folder's timestamps), every
scenario folder coperc writes holds one fixed set of CAVs at all its timestamps: `coperc dataset`
starts a new folder (`scenario_part_name`) when the set changes or the traffic resets. CAV folders
are the ids zero-padded to 6 digits (`cav_folder_name`), so they sort the same as strings and as
numbers; the loader reads them and real OPV2V's unpadded ones alike.

The loader returns torch tensors in coperc's conventions (docs/conventions.md): single-CAV samples from
`Opv2vDataset`, ego-first groups of CAVs from `Opv2vGroupDataset`. A missing or corrupt file
raises `DatasetError` naming it; with `on_error="skip"` the sample is skipped, counted in
`skipped` and reported by a `DatasetWarning`.
"""

from __future__ import annotations

import bisect
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Literal

import cv2
import numpy as np
import torch
import yaml
from torch.utils.data import Dataset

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
from coperc.geometry import BevGrid, invert, pose_matrix, yaw_of

if TYPE_CHECKING:  # the loader must not pull in the simulator and its renderer
    from coperc.config import Scenario
    from coperc.sim.sensors import CavObservation
    from coperc.sim.world import WorldFrame

OPV2V_GRID = BevGrid(256, 256, 0.390625)
BEV_FILES = ("bev_dynamic", "bev_static", "bev_lane")  # the class order of docs/conventions.md
VISIBILITY_FILES = ("bev_visibility", "bev_visibility_corp")
LIDAR_HEIGHT_M = 1.9  # the virtual LiDAR coperc writes: vehicle centre, OPV2V's usual height
PROTOCOL_FILE = "data_protocol.yaml"

_YAML_NAME = re.compile(r"\d+\.yaml")
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml: real OPV2V files are long

OnError = Literal["fail", "skip"]


class DatasetError(ValueError):
    """A dataset file is missing or corrupt; the message names the file, `path` holds it."""

    def __init__(self, message: str, path: Path | None = None):
        # One positional argument, so the error survives being re-raised from DataLoader workers.
        super().__init__(message)
        self.path = path


class DatasetWarning(UserWarning):
    """A bad sample was skipped (on_error="skip"); the message names the file."""


def _error(path: Path, reason: str) -> DatasetError:
    return DatasetError(f"{path}: {reason}", path)


def timestamp_name(index: int) -> str:
    """File stem of a frame: the frame index zero-padded to 6 digits, as OPV2V names them."""
    return f"{index:06d}"


CAV_FOLDER_DIGITS = 6


def cav_folder_name(cav_id: int) -> str:
    """Folder of a CAV: its id zero-padded to 6 digits, so that folders sort the same as strings
    (OpenCOOD) and as numbers. ValueError for an id that does not fit (negative or >= 10**6)."""
    cav_id = int(cav_id)
    if not 0 <= cav_id < 10 ** CAV_FOLDER_DIGITS:
        raise ValueError(f"CAV id {cav_id}: expected 0 to {10 ** CAV_FOLDER_DIGITS - 1} for a "
                         f"{CAV_FOLDER_DIGITS}-digit folder name")
    return f"{cav_id:0{CAV_FOLDER_DIGITS}d}"


def scenario_part_name(base: str, part: int) -> str:
    """Folder of the `part`-th (from 0) run of frames with one fixed set of CAVs in a scenario:
    `base` for the first, then `<base>_part0001`, `<base>_part0002`, ... (sorted as written)."""
    if part < 0:
        raise ValueError(f"part: expected 0 or more, got {part}")
    return base if part == 0 else f"{base}_part{part:04d}"


# --- writer ------------------------------------------------------------------------------------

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
    return doc


def depth_png(depth: np.ndarray) -> np.ndarray:
    """Metres (float) -> uint16 millimetres, rounded and clipped to 65535 (0 stays "nothing in range")."""
    return np.clip(np.round(np.asarray(depth, dtype=np.float64) * 1000.0), 0, 65535).astype(np.uint16)


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    path.write_bytes(data.tobytes())


def _mask_png(mask: np.ndarray) -> np.ndarray:
    return np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8)


def write_frame(root: str | Path, split: str, scenario_name: str, frame: WorldFrame,
                observations: dict[int, CavObservation], comm_range_m: float, aux_labels: bool = False) -> None:
    """Write every CAV's images, BEV targets and yaml for one frame (timestamp = frame index).

    aux_labels: also each camera's per-pixel depth (`<ts>_depth<i>.png`, uint16 millimetres, 0 where
    nothing is in range, 65535 at or beyond 65.5 m) and class (`<ts>_labels<i>.png`, uint8 index into
    coperc.sim.render.PIXEL_CLASSES: 0 other, 1 road, 2 lane, 3 vehicle, 4 building), files OPV2V's
    loaders ignore.
    """
    stem = timestamp_name(frame.index)
    for cav_id, obs in observations.items():
        if obs.frame != frame.index:
            raise ValueError(f"observation of CAV {cav_id} is of frame {obs.frame}, not {frame.index}")
        images = np.asarray(obs.images)
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"CAV {cav_id}: images must be (Ncam, H, W, 3) uint8 RGB, "
                             f"got {images.shape} {images.dtype}")
        folder = Path(root) / split / scenario_name / cav_folder_name(cav_id)
        folder.mkdir(parents=True, exist_ok=True)
        for i, image in enumerate(images):
            _write_png(folder / f"{stem}_camera{i}.png", image[..., ::-1])  # cv2 writes BGR
        for name, mask in zip(BEV_FILES, obs.bev):
            _write_png(folder / f"{stem}_{name}.png", _mask_png(mask))
        for name, mask in zip(VISIBILITY_FILES, (obs.visibility, obs.visibility_corp)):
            _write_png(folder / f"{stem}_{name}.png", _mask_png(mask))
        if aux_labels:
            for i, (depth, labels) in enumerate(zip(obs.depth, obs.pixel_labels)):
                _write_png(folder / f"{stem}_depth{i}.png", depth_png(depth))
                _write_png(folder / f"{stem}_labels{i}.png", np.asarray(labels, dtype=np.uint8))
        # The yaml goes last: samples are indexed by their yaml, so an interrupted write leaves
        # no half-written sample behind.
        text = yaml.safe_dump(opv2v_annotation(obs, frame, comm_range_m), sort_keys=False)
        (folder / f"{stem}.yaml").write_text(text, encoding="utf-8")


def write_protocol(root: str | Path, split: str, scenario_name: str, scenario: Scenario,
                   cav_ids: tuple[int, ...] | None = None) -> Path:
    """Write `data_protocol.yaml` describing a scenario folder; returns its path.

    cav_ids: the fixed set of CAVs the folder holds (recorded, and counted as `cavs`); None
    records the scenario's cavs.count only.
    """
    cams = scenario.cameras
    doc = {
        "format": "OPV2V camera track, written by coperc (simulated with highway-env, not CARLA)",
        "conventions": "CARLA left-handed frame (x forward, y right, z up), degrees, speeds km/h",
        "source_scenario": str(scenario.source) if scenario.source is not None else scenario.name,
        "env": scenario.env.id,
        "seed": int(scenario.seed),
        "frame_rate_hz": int(scenario.frame_rate),
        "timestamps": "simulated frame index, zero-padded to 6 digits",
        "cavs": int(scenario.cavs.count) if cav_ids is None else len(cav_ids),
        **({} if cav_ids is None else {
            "cav_ids": [int(c) for c in sorted(cav_ids)],
            "cav_folders": f"the CAV id zero-padded to {CAV_FOLDER_DIGITS} digits; the same CAVs at "
                           "every timestamp of this folder"}),
        "comm_range_m": float(scenario.comm.range_m),
        "cameras": [{"file": f"camera{i}", "name": m.name, "width": int(cams.width),
                     "height": int(cams.height), "fov_deg": float(cams.fov_deg)}
                    for i, m in enumerate(cams.mounts)],
        "lidar": f"none recorded; lidar_pose is a virtual sensor {LIDAR_HEIGHT_M} m above the "
                 "vehicle centre",
        "bev_grid": {"cells": [int(scenario.bev.cells)] * 2, "resolution": float(scenario.bev.resolution)},
        "bev_files": {"bev_dynamic": "vehicles (this CAV excluded)", "bev_static": "drivable area",
                      "bev_lane": "lane boundary markings",
                      "bev_visibility": "vehicles this CAV's cameras see",
                      "bev_visibility_corp": "vehicles any CAV's cameras see"},
    }
    folder = Path(root) / split / scenario_name
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / PROTOCOL_FILE
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return path


# --- annotations -------------------------------------------------------------------------------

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

    @property
    def bev_pose(self) -> np.ndarray:
        """(4, 4) BEV-frame-to-world: `pose` moved to the centre of the BEV grid."""
        return self.pose @ self.bev_to_vehicle


def _lookup(doc: dict, key: str, path: Path) -> Any:
    value: Any = doc
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            raise _error(path, f"missing key '{key}'")
        value = value[part]
    return value


def _numbers(value: Any, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    try:
        # float64 conversion also reads '1e-05', which YAML 1.1 loaders return as a string.
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _error(path, f"'{key}': expected numbers of shape {shape}, got {value!r}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise _error(path, f"'{key}': expected finite numbers of shape {shape}, got {value!r}")
    return arr


def _grid(doc: dict, path: Path) -> BevGrid:
    if "bev_grid" not in doc:
        return OPV2V_GRID
    cells = _numbers(_lookup(doc, "bev_grid.cells", path), "bev_grid.cells", (2,), path)
    res = float(_numbers(_lookup(doc, "bev_grid.resolution", path), "bev_grid.resolution", (), path))
    if np.any(cells < 1) or np.any(cells != np.round(cells)) or res <= 0:
        raise _error(path, f"'bev_grid': expected positive integer cells and resolution, "
                           f"got {doc['bev_grid']!r}")
    return BevGrid(int(cells[0]), int(cells[1]), res)


def _vehicles(doc: dict, path: Path) -> dict[int, VehicleBox]:
    raw = _lookup(doc, "vehicles", path)
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise _error(path, f"'vehicles': expected a mapping, got {type(raw).__name__}")
    out = {}
    for vid, entry in raw.items():
        try:
            vehicle_id = int(vid)
        except (TypeError, ValueError):
            raise _error(path, f"'vehicles': id {vid!r} is not an integer") from None
        if not isinstance(entry, dict):
            raise _error(path, f"'vehicles.{vid}': expected a mapping")
        num = {}
        for name, shape in (("location", (3,)), ("center", (3,)), ("angle", (3,)),
                            ("extent", (3,)), ("speed", ())):
            if name not in entry:
                raise _error(path, f"missing key 'vehicles.{vid}.{name}'")
            num[name] = _numbers(entry[name], f"vehicles.{vid}.{name}", shape, path)
        # OpenCOOD adds `center` to `location` in world axes to get the box centre.
        centre = num["location"] + num["center"]
        out[vehicle_id] = VehicleBox(pose=pose_from_carla([*centre, *num["angle"]]),
                                     extent=num["extent"], speed=mps_from_kmh(num["speed"]))
    return out


def read_annotation(path: str | Path) -> Opv2vAnnotation:
    """Parse one OPV2V yaml (coperc-written or real) into coperc's frames; DatasetError if bad."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise _error(path, "missing file") from None
    except UnicodeDecodeError:
        raise _error(path, "not a UTF-8 text file") from None
    except OSError as exc:
        raise _error(path, f"cannot read: {exc.strerror}") from None
    try:
        doc = yaml.load(text, Loader=_YAML_LOADER)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise _error(path, f"malformed YAML{at}: {getattr(exc, 'problem', None) or exc}") from None
    if not isinstance(doc, dict):
        raise _error(path, "expected a YAML mapping")
    pose = pose_from_carla(_numbers(_lookup(doc, "true_ego_pos", path), "true_ego_pos", (6,), path))
    lidar = _numbers(_lookup(doc, "lidar_pose", path), "lidar_pose", (6,), path)
    count = 0
    while f"camera{count}" in doc:
        count += 1
    if count == 0:
        raise _error(path, "missing key 'camera0'")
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
        grid=grid, vehicles=_vehicles(doc, path), bev_to_vehicle=bev_to_vehicle)


def vehicles_in_ego_frame(annotation: Opv2vAnnotation) -> dict[int, tuple[float, float, float]]:
    """Vehicle id -> (x, y, yaw) of its box centre in the annotating CAV's vehicle frame (not the
    BEV frame: for real OPV2V, subtract `bev_to_vehicle`'s half cell to place them on its maps)."""
    to_ego = invert(annotation.pose)
    out = {}
    for vid, box in annotation.vehicles.items():
        rel = to_ego @ box.pose
        out[vid] = (float(rel[0, 3]), float(rel[1, 3]), yaw_of(rel))
    return out


# --- images ------------------------------------------------------------------------------------

def _read_png(path: Path, flags: int) -> np.ndarray:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise _error(path, "missing file") from None
    except OSError as exc:
        raise _error(path, f"cannot read: {exc.strerror}") from None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if image is None:
        raise _error(path, "not a readable PNG image (corrupt or truncated)")
    return image


def _read_mask(path: Path, grid: BevGrid) -> np.ndarray:
    image = _read_png(path, cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:  # OPV2V's labels may be saved as colour images; any channel lit counts
        image = image.max(axis=2)
    if image.shape != (grid.height, grid.width):
        raise _error(path, f"is {image.shape[0]}x{image.shape[1]} pixels, expected the "
                           f"{grid.height}x{grid.width} BEV grid")
    return image > 0


# --- datasets ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class SampleKey:
    """One CAV at one timestamp: where its files are."""

    scenario: str
    cav_id: int
    timestamp: str  # the file stem, e.g. "000069"
    folder: Path

    @property
    def yaml_path(self) -> Path:
        """The sample's annotation file."""
        return self.folder / f"{self.timestamp}.yaml"

    def png(self, name: str) -> Path:
        """The sample's `<ts>_<name>.png` file."""
        return self.folder / f"{self.timestamp}_{name}.png"


def _is_int(name: str) -> bool:
    return re.fullmatch(r"-?\d+", name) is not None


def _scan(split_dir: Path) -> list[SampleKey]:
    keys = []
    for scenario in sorted(e.name for e in os.scandir(split_dir) if e.is_dir()):
        scenario_dir = split_dir / scenario
        cavs = [(int(e.name), e.name) for e in os.scandir(scenario_dir) if e.is_dir() and _is_int(e.name)]
        # Roadside units have negative ids in the OPV2V family; they must never come first (ego).
        for cav, name in sorted(cavs, key=lambda c: (c[0] < 0, c[0])):
            folder = scenario_dir / name
            stems = sorted(name[:-5] for name in os.listdir(folder) if _YAML_NAME.fullmatch(name))
            keys.extend(SampleKey(scenario, cav, stem, folder) for stem in stems)
    return keys


class Opv2vDataset(Dataset):
    """Single-CAV samples of an OPV2V-layout split (coperc-written or real OPV2V).

    Each item is a dict of tensors in the conventions of docs/conventions.md:
      images (Ncam, 3, H, W) float32 in [0, 1], RGB;  intrinsics (Ncam, 3, 3) float32 (rescaled
      with image_size);  cam_to_ego (Ncam, 4, 4) float32, OpenCV camera axes -> this CAV's
      vehicle frame;  bev (3, Hb, Wb) float32 (vehicle, drivable, lane);  visibility,
      visibility_corp (Hb, Wb) float32;  pose (4, 4) float64 vehicle-to-world (coperc world);
      scenario (str), cav_id (int, whether its folder is zero-padded or not), timestamp (int).
    Label pixels > 0 are 1. Indexing lists folders only; files are read when an item is asked for.

    The maps are a `BevGrid` centred on the origin of the sample's "vehicle frame" (cam_to_ego,
    pose, agent_to_ego all use it). For coperc's files that is the vehicle frame itself. Real
    OPV2V maps centre their cells half a cell forward and left of coperc's, so for them that
    frame is the vehicle frame moved by that half cell (`Opv2vAnnotation.bev_to_vehicle`, 0.195 m
    each way on OPV2V's grid): the pixels stay as OPV2V drew them, and every cell lies where
    coperc's grid geometry says it does.

    on_error: "fail" raises DatasetError on a bad sample; "skip" warns (DatasetWarning), records
    the file in `skipped` and returns the next good sample instead. With DataLoader workers
    each worker keeps its own `skipped`.
    max_agents, comm_range_m: used by `group` (ego included in max_agents).
    image_size: (height, width) to resize camera images to, or None to keep them.
    """

    def __init__(self, root: str | Path, split: str, *, on_error: OnError = "fail", max_agents: int = 5,
                 comm_range_m: float = 70.0, image_size: tuple[int, int] | None = None):
        if on_error not in ("fail", "skip"):
            raise ValueError(f"on_error: expected 'fail' or 'skip', got {on_error!r}")
        if max_agents < 1:
            raise ValueError(f"max_agents: expected at least 1, got {max_agents}")
        if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
            raise ValueError(f"image_size: expected (height, width) of positive ints, got {image_size!r}")
        self.root = Path(root)
        self.split = split
        self.on_error = on_error
        self.max_agents = int(max_agents)
        self.comm_range_m = float(comm_range_m)
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        split_dir = self.root / split
        if not split_dir.is_dir():
            raise _error(split_dir, "no such dataset folder")
        self.keys: list[SampleKey] = _scan(split_dir)
        if not self.keys:
            raise _error(split_dir, "no samples (<scenario>/<cav_id>/<timestamp>.yaml) found")
        self.frames: dict[tuple[str, str], list[SampleKey]] = {}
        self.tracks: dict[tuple[str, int], list[SampleKey]] = {}  # each CAV's samples, in time order
        for key in self.keys:
            self.frames.setdefault((key.scenario, key.timestamp), []).append(key)
            self.tracks.setdefault((key.scenario, key.cav_id), []).append(key)
        for track in self.tracks.values():
            track.sort(key=lambda k: int(k.timestamp))
        self.skipped: dict[str, str] = {}
        self._bad: set[int] = set()

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return _get_with_policy(self, len(self.keys), index, lambda i: self.load(self.keys[i]), self._bad)

    def annotation(self, index: int) -> Opv2vAnnotation:
        """The parsed yaml of sample `index` (DatasetError if it is bad, whatever on_error says)."""
        return read_annotation(self.keys[index].yaml_path)

    def load(self, key: SampleKey, annotation: Opv2vAnnotation | None = None) -> dict[str, Any]:
        """Read one sample (raises DatasetError naming the bad file; no skipping here)."""
        ann = annotation if annotation is not None else read_annotation(key.yaml_path)
        images, intrinsics, size = [], [], None
        for i in range(len(ann.intrinsics)):
            path = key.png(f"camera{i}")
            image = _read_png(path, cv2.IMREAD_COLOR)[..., ::-1]  # BGR on disk
            size = size or image.shape[:2]
            if image.shape[:2] != size:
                raise _error(path, f"is {image.shape[1]}x{image.shape[0]} pixels, camera0 is "
                                   f"{size[1]}x{size[0]}")
            k = ann.intrinsics[i].copy()
            if self.image_size is not None and image.shape[:2] != self.image_size:
                h, w = self.image_size
                shrink = h * w < image.shape[0] * image.shape[1]
                # Pixel coordinates are continuous with the image corner at 0 (cx = W/2 is the
                # centre), so resizing scales the first two rows of K by the size ratios.
                k[0] *= w / image.shape[1]
                k[1] *= h / image.shape[0]
                image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            images.append(np.ascontiguousarray(image))
            intrinsics.append(k)
        # The maps are a BevGrid centred on the BEV frame (the vehicle frame except for real OPV2V).
        cam_to_ego = invert(ann.bev_to_vehicle) @ ann.cam_to_vehicle
        bev = np.stack([_read_mask(key.png(name), ann.grid) for name in BEV_FILES])
        vis, corp = (_read_mask(key.png(name), ann.grid) for name in VISIBILITY_FILES)
        aux = self._aux_labels(key, len(images), size)
        return {**aux,
            "images": torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0),
            "intrinsics": torch.from_numpy(np.stack(intrinsics)).float(),
            "cam_to_ego": torch.from_numpy(cam_to_ego).float(),
            "bev": torch.from_numpy(bev).float(),
            "visibility": torch.from_numpy(vis).float(),
            "visibility_corp": torch.from_numpy(corp).float(),
            "pose": torch.from_numpy(ann.bev_pose),
            "scenario": key.scenario,
            "cav_id": key.cav_id,
            "timestamp": int(key.timestamp),
        }

    def _aux_labels(self, key: SampleKey, cameras: int, size: tuple[int, int] | None) -> dict[str, torch.Tensor]:
        """"depth" (Ncam, H, W) metres and "pixel_labels" (Ncam, H, W) long from `coperc dataset
        --aux-labels` files, resized (nearest) like the images; {} for a sample without them."""
        if not key.png("depth0").is_file():
            return {}
        depths, labels = [], []
        for i in range(cameras):
            for name, out, scale in ((f"depth{i}", depths, 1e-3), (f"labels{i}", labels, 1)):
                path = key.png(name)
                plane = _read_png(path, cv2.IMREAD_UNCHANGED)
                if plane.ndim != 2 or plane.shape != size:
                    raise _error(path, f"is {plane.shape[::-1]} pixels, expected one {size[1]}x{size[0]} plane")
                if self.image_size is not None and plane.shape != self.image_size:
                    plane = cv2.resize(plane, self.image_size[::-1], interpolation=cv2.INTER_NEAREST)
                out.append(plane.astype(np.float32) * scale if scale != 1 else plane.astype(np.int64))
        return {"depth": torch.from_numpy(np.stack(depths)), "pixel_labels": torch.from_numpy(np.stack(labels))}

    def peer_sample(self, peer: SampleKey, delay: int) -> SampleKey | None:
        """`peer`'s newest sample at least `delay` timestamps (simulated frames) older than `peer`
        itself: what its message shows when the link takes that long (None: none so old)."""
        if delay <= 0:
            return peer
        track = self.tracks[(peer.scenario, peer.cav_id)]
        at = bisect.bisect_right(track, int(peer.timestamp) - delay, key=lambda k: int(k.timestamp))
        return track[at - 1] if at else None

    def group(self, ego: SampleKey, peer_delay: int = 0) -> dict[str, Any]:
        """The ego and the other CAVs of its scenario at its timestamp, padded to `max_agents`.

        peer_delay: the peers are seen as they were `peer_delay` simulated frames earlier (their
        newest sample at least that old, see `peer_sample`), placed with their pose then: what a
        link with that latency delivers. A CAV with no sample that old is left out.
        Peers within `comm_range_m` (2-D distance between vehicle positions) are taken nearest
        first. Per-agent keys gain a leading A axis (cam_to_ego stays each camera in its own
        agent's vehicle frame); `present` (A,) bool marks real agents, `agent_to_ego` (A, 4, 4)
        float32 maps each agent's vehicle frame into the ego's, `cav_id` (A,) int64 is -1 for
        padding, `timestamps` (A,) int64 the time of each agent's sample (-1 for padding). Padding
        is zeros, with identity for transforms and intrinsics. A bad ego file
        raises DatasetError; a bad peer raises too with on_error="fail", else it is left out.
        """
        agents = [self.load(ego)]
        ego_pose = agents[0]["pose"].numpy()
        candidates = []
        for now in self.frames[(ego.scenario, ego.timestamp)]:
            key = self.peer_sample(now, peer_delay) if now != ego else None
            if key is None:
                continue
            try:
                ann = read_annotation(key.yaml_path)
            except DatasetError as exc:
                self._record(exc)
                continue
            distance = math.hypot(*(ann.bev_pose[:2, 3] - ego_pose[:2, 3]))
            if distance <= self.comm_range_m:
                candidates.append((distance, key.cav_id, key, ann))
        for _, _, key, ann in sorted(candidates, key=lambda c: c[:2]):
            if len(agents) == self.max_agents:
                break
            try:
                sample = self.load(key, ann)
                for name in ("images", "intrinsics", "bev"):
                    if sample[name].shape != agents[0][name].shape:
                        raise _error(key.yaml_path, f"'{name}' is {tuple(sample[name].shape)}, the ego's "
                                                    f"is {tuple(agents[0][name].shape)}")
            except DatasetError as exc:
                self._record(exc)
                continue
            agents.append(sample)
        return _stack_agents(agents, self.max_agents, ego_pose)

    def _record(self, exc: DatasetError) -> None:
        """Raise `exc` under on_error="fail"; otherwise count it and warn once per file."""
        if self.on_error == "fail":
            raise exc
        where = str(exc.path) if exc.path is not None else str(exc)
        if where not in self.skipped:
            self.skipped[where] = str(exc)
            warnings.warn(f"skipping bad sample: {exc}", DatasetWarning, stacklevel=3)


def _get_with_policy(dataset: Opv2vDataset, count: int, index: int,
                     load: Callable[[int], dict[str, Any]], bad: set[int]) -> dict[str, Any]:
    """load(index); under on_error="skip" a bad item is remembered and the next good one returned."""
    if not -count <= index < count:
        raise IndexError(f"index {index} out of range for {count} items")
    index %= count
    for step in range(count):
        i = (index + step) % count
        if i in bad:
            continue
        try:
            return load(i)
        except DatasetError as exc:
            dataset._record(exc)
            bad.add(i)
    raise _error(dataset.root / dataset.split, "every sample was skipped as bad")


def _stack_agents(agents: list[dict[str, Any]], max_agents: int, ego_pose: np.ndarray) -> dict[str, Any]:
    first = agents[0]
    out: dict[str, Any] = {}
    for name in ("images", "bev", "visibility", "visibility_corp"):
        out[name] = torch.zeros((max_agents, *first[name].shape), dtype=first[name].dtype)
    for name in ("intrinsics", "cam_to_ego", "pose"):
        eye = torch.eye(first[name].shape[-1], dtype=first[name].dtype)
        out[name] = eye.expand(max_agents, *first[name].shape).clone()
    out["agent_to_ego"] = torch.eye(4).expand(max_agents, 4, 4).clone()
    out["present"] = torch.zeros(max_agents, dtype=torch.bool)
    out["cav_id"] = torch.full((max_agents,), -1, dtype=torch.int64)
    out["timestamps"] = torch.full((max_agents,), -1, dtype=torch.int64)
    world_to_ego = invert(ego_pose)
    for a, sample in enumerate(agents):
        for name in ("images", "bev", "visibility", "visibility_corp", "intrinsics", "cam_to_ego", "pose"):
            out[name][a] = sample[name]
        out["agent_to_ego"][a] = torch.from_numpy(world_to_ego @ sample["pose"].numpy()).float()
        out["present"][a] = True
        out["cav_id"][a] = sample["cav_id"]
        out["timestamps"][a] = sample["timestamp"]
    out["scenario"] = first["scenario"]
    out["timestamp"] = first["timestamp"]
    return out


class Opv2vGroupDataset(Dataset):
    """Cooperative samples: one `Opv2vDataset.group` per (scenario, timestamp, ego).

    egos="first": the first CAV folder present at each timestamp is the ego, as OpenCOOD/CoBEVT
    evaluate; egos="all": every CAV takes a turn. A group whose ego is bad is skipped under the
    dataset's on_error="skip" (the next good group is returned), like single samples.
    """

    def __init__(self, dataset: Opv2vDataset, egos: Literal["first", "all"] = "first"):
        if egos not in ("first", "all"):
            raise ValueError(f"egos: expected 'first' or 'all', got {egos!r}")
        self.dataset = dataset
        frames = sorted(dataset.frames.items(), key=lambda item: (item[0][0], int(item[0][1])))
        self.egos: list[SampleKey] = [
            key for _, keys in frames for key in (keys[:1] if egos == "first" else keys)]
        self._bad: set[int] = set()

    def __len__(self) -> int:
        return len(self.egos)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return _get_with_policy(self.dataset, len(self.egos), index,
                                lambda i: self.dataset.group(self.egos[i]), self._bad)
