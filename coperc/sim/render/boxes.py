"""Vehicles and buildings as upright boxes, ray cast into every camera of a rig.

Boxes are ray cast pixel by pixel, but only inside each box's projected screen rectangle
(computed after clipping the box at the near plane, so boxes partly behind the camera are
right) and in one vectorised pass for all cameras and boxes. The nearest hit wins, so whatever
a building or a vehicle hides is absent from the image and from the vehicle ids.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from coperc.geometry import invert
from coperc.sim.render.looks import BUILDING_COLOURS
from coperc.sim.world import WorldFrame

NEAR_M = 0.05          # near clipping plane (camera depth, metres)

BODY_TOP_M = 0.95      # car body height; the cabin sits on top, up to VehicleState.height
CABIN_LENGTH = 0.52    # cabin length / vehicle length
CABIN_WIDTH = 0.86     # cabin width / vehicle width
CABIN_SHIFT = -0.06    # cabin centre behind the vehicle centre, in vehicle lengths

BODY_BOX, CABIN_BOX, BUILDING_BOX = 0, 1, 2  # what a box is (Prims.material), for its shading

# Corner signs of a unit box and its 12 edges (pairs of corner indices).
_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if np.sum(_CORNERS[a] != _CORNERS[b]) == 1])


@dataclass(frozen=True)
class Prims:
    """Upright boxes to ray cast, world frame: centre (P, 3), yaw (P,), half sizes (P, 3)."""

    centre: np.ndarray
    yaw: np.ndarray
    half: np.ndarray
    material: np.ndarray     # (P,) BODY_BOX, CABIN_BOX or BUILDING_BOX
    colour: np.ndarray       # (P, 3) float32 base colour
    vehicle_id: np.ndarray   # (P,) int32, -1 for buildings
    key: np.ndarray          # (P,) float32, a stable per-box number for window patterns


def scene_prims(frame: WorldFrame, cav_id: int, reach: float) -> Prims:
    """The boxes of every vehicle (body + cabin) but the CAV itself and every occluder in reach."""
    me = frame.vehicle(cav_id)
    rows = []  # (x, y, z, yaw, half_l, half_w, half_h, material, r, g, b, vehicle_id, key)
    for v in frame.vehicles:
        if v.vehicle_id == cav_id or np.hypot(v.x - me.x, v.y - me.y) - v.length > reach:
            continue
        r, g, b = (c / 255.0 for c in v.colour)
        body = min(BODY_TOP_M, v.height)
        rows.append((v.x, v.y, body / 2, v.yaw, v.length / 2, v.width / 2, body / 2, BODY_BOX,
                     r, g, b, v.vehicle_id, 0.0))
        if v.height > body:
            shift = CABIN_SHIFT * v.length
            rows.append((v.x + shift * np.cos(v.yaw), v.y + shift * np.sin(v.yaw),
                         (body + v.height) / 2, v.yaw, CABIN_LENGTH * v.length / 2,
                         CABIN_WIDTH * v.width / 2, (v.height - body) / 2, CABIN_BOX,
                         r, g, b, v.vehicle_id, 0.0))
    for o in frame.occluders:
        if np.hypot(o.x - me.x, o.y - me.y) - np.hypot(o.length, o.width) / 2 > reach:
            continue
        # A stable hash of the footprint picks the facade colour and which windows are lit.
        key = zlib.crc32(np.round([o.x, o.y, o.length, o.width], 2).tobytes())
        colour = BUILDING_COLOURS[key % len(BUILDING_COLOURS)]
        rows.append((o.x, o.y, o.height / 2, o.yaw, o.length / 2, o.width / 2, o.height / 2,
                     BUILDING_BOX, *colour, -1, float(key % 9973)))
    table = np.array(rows, dtype=np.float64).reshape(-1, 13)
    return Prims(
        centre=table[:, 0:3], yaw=table[:, 3], half=table[:, 4:7],
        material=table[:, 7].astype(np.int64), colour=table[:, 8:11].astype(np.float32),
        vehicle_id=table[:, 11].astype(np.int32), key=table[:, 12].astype(np.float32))


@dataclass(frozen=True)
class Hits:
    """The visible box surface at each pixel where a box is nearest (one entry per pixel)."""

    pixel: np.ndarray        # (n,) flat pixel index
    prim: np.ndarray         # (n,) index into the Prims
    depth: np.ndarray        # (n,) camera-frame z of the hit
    face: np.ndarray         # (n,) 0 +x, 1 -x, 2 +y, 3 -y, 4 +z (top), 5 -z, in box axes
    local: np.ndarray        # (n, 3) float32 hit point in the box frame (origin at its centre)


def _screen_rects(cam_pts: np.ndarray, k: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel rectangles [c0, c1) x [r0, r1) whose centres the boxes may cover, (C, P, 4).

    cam_pts: (C, P, 8, 3) box corners in camera frames. The box is first clipped at the near
    plane: its visible part is the convex hull of the corners in front of the plane and of the
    points where its edges cross it, so the rectangle of their projections bounds it exactly.
    """
    z = cam_pts[..., 2]
    a, b = cam_pts[..., _EDGES[:, 0], :], cam_pts[..., _EDGES[:, 1], :]
    za, zb = a[..., 2], b[..., 2]
    crosses = (za - NEAR_M) * (zb - NEAR_M) < 0
    s = np.where(crosses, (NEAR_M - za) / np.where(crosses, zb - za, 1.0), 0.0)
    pts = np.concatenate([cam_pts, a + s[..., None] * (b - a)], axis=-2)   # (C, P, 20, 3)
    valid = np.concatenate([z >= NEAR_M, crosses], axis=-1)
    depth = np.where(valid, pts[..., 2], 1.0)
    fx, fy = k[:, 0, 0, None, None], k[:, 1, 1, None, None]
    cx, cy = k[:, 0, 2, None, None], k[:, 1, 2, None, None]
    u = fx * pts[..., 0] / depth + cx
    v = fy * pts[..., 1] / depth + cy
    umin = np.where(valid, u, np.inf).min(-1)
    umax = np.where(valid, u, -np.inf).max(-1)
    vmin = np.where(valid, v, np.inf).min(-1)
    vmax = np.where(valid, v, -np.inf).max(-1)
    # Pixel c's centre c + 0.5 lies in [umin, umax] for c in [ceil(umin - 0.5), floor(umax - 0.5)].
    with np.errstate(invalid="ignore"):  # boxes wholly behind the plane: inf - inf, cleared below
        rects = np.stack([np.clip(np.ceil(umin - 0.5), 0, width),
                          np.clip(np.floor(umax - 0.5) + 1, 0, width),
                          np.clip(np.ceil(vmin - 0.5), 0, height),
                          np.clip(np.floor(vmax - 0.5) + 1, 0, height)], axis=-1)
    rects[~valid.any(-1)] = 0
    return rects.astype(np.int64)


def cast_boxes(prims: Prims, cam_to_world: np.ndarray, k: np.ndarray, width: int,
                height: int) -> Hits:
    """Ray cast every box in every camera (cam_to_world (C, 4, 4)); keep the nearest hit per pixel."""
    ncam = len(cam_to_world)
    if len(prims.yaw) == 0:
        return _no_hits()
    cos, sin = np.cos(prims.yaw), np.sin(prims.yaw)
    box_rot = np.zeros((len(cos), 3, 3))
    box_rot[:, 0, 0], box_rot[:, 0, 1], box_rot[:, 1, 0], box_rot[:, 1, 1] = cos, -sin, sin, cos
    box_rot[:, 2, 2] = 1.0
    corners = prims.centre[:, None] + np.einsum("pij,pkj->pki", box_rot, _CORNERS[None] * prims.half[:, None])
    world_to_cam = invert(cam_to_world)
    cam_pts = np.einsum("cij,pkj->cpki", world_to_cam[:, :3, :3], corners) + world_to_cam[:, None, None, :3, 3]
    rects = _screen_rects(cam_pts, k, width, height)
    sizes = (rects[..., 1] - rects[..., 0]) * (rects[..., 3] - rects[..., 2])
    cam_idx, prim_idx = np.nonzero(sizes > 0)
    if len(cam_idx) == 0:
        return _no_hits()

    # Per (camera, box) pair, the ray of pixel (col, row) in box axes is affine in col and row:
    # d = A col + B row + C, from the camera-to-box rotation M and the pinhole ray
    # ((col + 0.5 - cx) / fx, (row + 0.5 - cy) / fy, 1).
    rot = np.einsum("pji,cjk->cpik", box_rot, cam_to_world[:, :3, :3])[cam_idx, prim_idx]  # (Q, 3, 3)
    kq = k[cam_idx]
    fx, fy, cx, cy = kq[:, 0, 0, None], kq[:, 1, 1, None], kq[:, 0, 2, None], kq[:, 1, 2, None]
    coef_a = rot[:, :, 0] / fx
    coef_b = rot[:, :, 1] / fy
    coef_c = rot[:, :, 2] + coef_a * (0.5 - cx) + coef_b * (0.5 - cy)
    origin = np.einsum("pji,cpj->cpi", box_rot, cam_to_world[:, None, :3, 3] - prims.centre[None])[cam_idx, prim_idx]
    half = prims.half[prim_idx]

    # Expand every pair into the pixels of its rectangle, all pairs in one flat array.
    rect = rects[cam_idx, prim_idx]
    count = sizes[cam_idx, prim_idx]
    rect_w = rect[:, 1] - rect[:, 0]
    spread = lambda values: np.repeat(values.astype(np.float32).T, count, axis=-1)  # noqa: E731
    offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    row_off, col_off = np.divmod(offset, np.repeat(rect_w, count))
    col = np.repeat(rect[:, 0], count) + col_off
    row = np.repeat(rect[:, 2], count) + row_off
    d = spread(coef_a) * col.astype(np.float32) + spread(coef_b) * row.astype(np.float32) + spread(coef_c)
    lo, hi = spread(-half - origin), spread(half - origin)

    # Slab test in box axes, all three axes at once: (3, N).
    positive = d > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        enter = np.where(positive, lo, hi) / d
        leave = np.where(positive, hi, lo) / d
    t_enter, t_leave = enter.max(axis=0), leave.min(axis=0)
    hit = np.nonzero((t_enter <= t_leave) & (t_enter > NEAR_M))[0]

    # Depth test: the nearest box wins each pixel.
    pair = np.repeat(np.arange(len(count)), count)[hit]
    pixel = cam_idx[pair] * (height * width) + row[hit] * width + col[hit]
    depth = t_enter[hit]
    zbuf = np.full(ncam * height * width, np.inf, dtype=np.float32)
    np.minimum.at(zbuf, pixel, depth)
    win = np.nonzero(depth == zbuf[pixel])[0]
    # Exact depth ties (touching faces) list a pixel twice: keep one.
    owner = np.empty(ncam * height * width, dtype=np.int64)
    owner[pixel[win]] = win
    win = win[owner[pixel[win]] == win]

    sel, owner_pair, depth = hit[win], pair[win], depth[win]
    # The ray enters through the face of the axis whose slab it enters last (first of ties).
    e0, e1, e2 = enter[0, sel], enter[1, sel], enter[2, sel]
    axis = np.where((e0 >= e1) & (e0 >= e2), 0, np.where(e1 >= e2, 1, 2))
    face = 2 * axis + positive[axis, sel]
    local = np.empty((len(sel), 3), dtype=np.float32)
    origin32 = origin.T.astype(np.float32)
    for i in range(3):
        np.multiply(depth, d[i].take(sel), out=local[:, i])
        local[:, i] += origin32[i].take(owner_pair)
    return Hits(pixel[win], prim_idx[owner_pair], depth, face, local)


def _no_hits() -> Hits:
    """No box seen anywhere."""
    none = np.zeros(0, dtype=np.int64)
    return Hits(none, none, np.zeros(0, np.float32), none, np.zeros((0, 3), np.float32))
