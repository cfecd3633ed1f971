"""Writing coperc's simulation in the OPV2V camera-track layout (coperc.data.layout).

Per CAV and frame: camera PNGs, BEV target PNGs, optionally per-pixel depth and class PNGs, and
the yaml annotation (coperc.data.annotation), written last; per scenario folder, its
`data_protocol.yaml`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import yaml

from coperc.data.annotation import opv2v_annotation
from coperc.data.layout import (
    BEV_FILES,
    CAV_FOLDER_DIGITS,
    LIDAR_HEIGHT_M,
    PROTOCOL_FILE,
    VISIBILITY_FILES,
    cav_folder_name,
    timestamp_name,
)

if TYPE_CHECKING:  # importing the writer must not pull in the simulator and its renderer
    from coperc.config import Scenario
    from coperc.sim.sensors import CavObservation
    from coperc.sim.world import WorldFrame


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
