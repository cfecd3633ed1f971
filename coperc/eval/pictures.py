"""Pictures people look at: coloured BEV maps, the world from above, camera montages.

Everything returns RGB uint8 arrays; `save_png` writes them (OpenCV wants BGR).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from coperc.sim.road import LineKind
from coperc.sim.sensors import CavObservation
from coperc.sim.world import WorldFrame

BACKGROUND = (35, 35, 40)
CLASS_COLOURS = {  # RGB per class, drawn in this order (later on top)
    1: (95, 95, 105),     # drivable area
    2: (235, 235, 235),   # lane boundaries
    0: (60, 140, 255),    # vehicles
}
UNSEEN_VEHICLE = (230, 90, 60)  # vehicles in the map that the sensing CAV cannot see
CAV_COLOURS = ((255, 80, 80), (80, 220, 80), (255, 200, 40), (200, 90, 255), (40, 220, 220),
               (255, 140, 0), (255, 105, 180), (170, 255, 60))


def colour_bev(bev: np.ndarray, visibility: np.ndarray | None = None) -> np.ndarray:
    """(3, H, W) class masks or probabilities -> (H, W, 3) RGB picture.

    Probabilities are blended by confidence; with `visibility`, vehicles the sensing CAV does
    not see are drawn in orange, which shows at a glance what cooperation could add.
    """
    bev = np.asarray(bev, dtype=np.float32)
    out = np.empty(bev.shape[1:] + (3,), dtype=np.float32)
    out[:] = BACKGROUND
    for cls, colour in CLASS_COLOURS.items():
        alpha = np.clip(bev[cls], 0.0, 1.0)[..., None]
        if cls == 0 and visibility is not None:
            seen = np.asarray(visibility, dtype=bool)[..., None]
            colour = np.where(seen, np.array(colour, np.float32), np.array(UNSEEN_VEHICLE, np.float32))
        out = out * (1.0 - alpha) + np.asarray(colour, np.float32) * alpha
    return out.round().astype(np.uint8)


def label(image: np.ndarray, text: str, origin: tuple[int, int] = (4, 14), scale: float = 0.4) -> np.ndarray:
    """Draw `text` with a dark outline so it reads on any background (in place; returns it)."""
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def draw_world(frame: WorldFrame, size: int = 768, margin_m: float = 30.0,
               highlight: Sequence[int] = ()) -> np.ndarray:
    """The world from above around the CAVs: road, lane lines, buildings, vehicles, CAVs marked.

    North (world +y) is up and east (+x) right. CAVs are coloured and numbered in
    `frame.cav_ids` order; `highlight` ids get a ring (the ego, say).
    """
    cavs = np.array([[frame.vehicle(c).x, frame.vehicle(c).y] for c in frame.cav_ids])
    centre = (cavs.min(axis=0) + cavs.max(axis=0)) / 2.0
    half = max(float(np.max(cavs.max(axis=0) - cavs.min(axis=0))) / 2.0 + margin_m, 20.0)
    scale = size / (2.0 * half)  # pixels per metre

    def px(points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)
        col = (pts[:, 0] - centre[0] + half) * scale
        row = (half - (pts[:, 1] - centre[1])) * scale
        return np.round(np.stack([col, row], axis=1) * 16).astype(np.int32)

    img = np.full((size, size, 3), (70, 105, 60), dtype=np.uint8)  # grass
    for poly in frame.road.drivable:
        cv2.fillPoly(img, [px(poly)], (90, 90, 95), cv2.LINE_AA, shift=4)
    for line in frame.road.lane_lines:
        if line.kind == LineKind.NONE:
            continue
        for seg in line.painted_segments():
            cv2.polylines(img, [px(seg)], False, (230, 230, 230), 1, cv2.LINE_AA, shift=4)
    for box in frame.occluders:
        cv2.fillPoly(img, [px(box.footprint())], (150, 120, 95), cv2.LINE_AA, shift=4)
        cv2.polylines(img, [px(box.footprint())], True, (90, 70, 55), 1, cv2.LINE_AA, shift=4)
    cav_index = {c: k for k, c in enumerate(frame.cav_ids)}
    for v in frame.vehicles:
        k = cav_index.get(v.vehicle_id)
        colour = CAV_COLOURS[k % len(CAV_COLOURS)] if k is not None else tuple(int(c) for c in v.colour)
        cv2.fillPoly(img, [px(v.footprint())], colour, cv2.LINE_AA, shift=4)
        cv2.polylines(img, [px(v.footprint())], True, (20, 20, 20), 1, cv2.LINE_AA, shift=4)
        if k is not None:
            nose = v.pose() @ np.array([v.length * 0.9, 0.0, 0.0, 1.0])
            centre_px, nose_px = px(np.array([[v.x, v.y], nose[:2]])) // 16
            cv2.line(img, tuple(int(c) for c in centre_px), tuple(int(c) for c in nose_px), colour, 2, cv2.LINE_AA)
            if v.vehicle_id in highlight:
                cv2.circle(img, tuple(int(c) for c in centre_px), int(4 * scale), (255, 255, 255), 2, cv2.LINE_AA)
            label(img, f"{k}:{v.vehicle_id}", (int(centre_px[0]) + 8, int(centre_px[1]) - 8), 0.5)
    label(img, f"frame {frame.index}  t={frame.time:.1f}s  {frame.appearance.lighting}"
          + ("  rain" if frame.appearance.rain > 0 else ""), (8, 20), 0.55)
    return img


def _mark_self(bev_picture: np.ndarray, obs: CavObservation, frame: WorldFrame) -> None:
    """Outline the sensing vehicle at the centre of its (resized) BEV picture, in place."""
    me = frame.vehicle(obs.vehicle_id)
    half = np.array([[me.length, me.width], [me.length, -me.width], [-me.length, -me.width],
                     [-me.length, me.width]]) / 2.0
    scale = bev_picture.shape[0] / obs.grid.height
    corners = (obs.grid.to_pixels(half) + 0.5) * scale
    cv2.polylines(bev_picture, [np.round(corners * 16).astype(np.int32)], True, (255, 255, 255), 1,
                  cv2.LINE_AA, shift=4)


def frame_picture(frame: WorldFrame, observations: Mapping[int, CavObservation],
                  camera_scale: int = 2) -> np.ndarray:
    """Every camera of every CAV beside its BEV ground truth, and the world from above."""
    rows = []
    for k, cav in enumerate(frame.cav_ids):
        obs = observations[cav]
        cams = []
        for name, image in zip(obs.camera_names, obs.images):
            big = cv2.resize(image, None, fx=camera_scale, fy=camera_scale, interpolation=cv2.INTER_NEAREST)
            cams.append(label(np.ascontiguousarray(big), name))
        row_h = cams[0].shape[0]
        bev = cv2.resize(colour_bev(obs.bev, obs.visibility), (row_h, row_h), interpolation=cv2.INTER_NEAREST)
        _mark_self(bev, obs, frame)
        label(bev, f"BEV {obs.grid.height * obs.grid.resolution:.0f} m")
        label(bev, "blue seen, orange hidden", (4, row_h - 6), 0.33)
        tag = f"CAV {k} (vehicle {cav})" + (" ego" if k == 0 else "")
        label(cams[0], tag, (4, row_h - 8), 0.45)
        sep = np.full((row_h, 3, 3), 255, dtype=np.uint8)
        parts = []
        for part in cams + [bev]:
            parts += [part, sep]
        rows.append(np.concatenate(parts[:-1], axis=1))
    left = np.concatenate(rows, axis=0)
    world = draw_world(frame, size=left.shape[0], highlight=frame.cav_ids[:1])
    gap = np.full((left.shape[0], 6, 3), 255, dtype=np.uint8)
    return np.concatenate([left, gap, world], axis=1)


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB picture as PNG, creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path
