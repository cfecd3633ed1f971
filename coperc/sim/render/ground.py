"""Where each camera pixel meets the ground, and the ground texture it samples there.

The ground (z = 0) is flat and the cameras are rigid on the vehicle, so the vehicle-frame ground
point of every pixel is fixed: it is computed once per camera rig (`ground_rays`), and each frame
only moves those points into the world and samples the ground texture there (cv2.remap).
Ground windows sit on a fixed lattice per level and are cached (`GroundClipmap`): a vehicle in a
lattice cell samples that cell's window, so a picture is a function of the frame alone, never of
what was rendered before (a dataset exported with a stride matches a fresh render of the same
frame).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from coperc.sim.camera import CameraRig
from coperc.sim.render.ground_texture import MAX_LOD, TEXEL_M, GroundWindow, RoadPaint, build_window
from coperc.sim.render.looks import low_beams
from coperc.sim.road import RoadGeometry

GROUND_TAPS = 2        # texture samples per pixel along its long ground footprint (anti-aliasing)
TAP_SPREAD_M = 4.0     # the taps of a pixel spread at most this far; the mip level does the rest
WINDOWS_PER_LEVEL = 16  # cached ground windows per level, enough for every CAV of a scenario


@dataclass(frozen=True)
class GroundRays:
    """Where every pixel's ray meets the ground, in the vehicle frame (fixed per rig).

    Pixels are flattened over cameras (index cam * H * W + row * W + col). `index` lists the
    pixels whose ground point is nearer than max_distance, sorted by mip level; pixels
    index[starts[l]:starts[l + 1]] sample levels l and l + 1, with weight `blend` on l + 1.
    """

    index: np.ndarray        # (M,) flat pixel index
    taps: np.ndarray         # (GROUND_TAPS, M, 2) vehicle-frame ground points
    starts: np.ndarray       # (MAX_LOD + 1,) slice starts by level (the last is M)
    blend: np.ndarray        # (M, 1) float32
    distance: np.ndarray     # (M,) float32 camera-to-ground distance
    beams: np.ndarray        # (M, 1) float32 own low-beam light
    reach: np.ndarray        # (MAX_LOD + 1,) metres around the vehicle each level is sampled in
    background: np.ndarray   # (Ncam * H * W,) bool: sky or ground beyond max_distance
    elevation: np.ndarray    # (Ncam * H * W,) float32 ray elevation sine, for the sky gradient


def ground_rays(rig: CameraRig, max_distance: float) -> GroundRays:
    """Trace every pixel of `rig` to the ground and pick each ground pixel's taps and mip level."""
    rays_cam = rig.pixel_rays()                                          # (C, H, W, 3)
    rays_all = np.einsum("cij,chwj->chwi", rig.cam_to_vehicle[:, :3, :3], rays_cam)
    cam_of = np.repeat(np.arange(rig.count), rig.height * rig.width)
    rays = rays_all.reshape(-1, 3)
    origin = rig.cam_to_vehicle[cam_of, :3, 3]                          # (N, 3) per pixel
    # Only rays that go down meet the ground; everything below is computed for those alone,
    # so sky rays (which never meet it) never enter the arithmetic.
    down = np.nonzero(rays[:, 2] < -1e-9)[0]
    scale = -origin[down, 2] / rays[down, 2]                            # ray parameter at z = 0
    distance = scale * np.linalg.norm(rays[down], axis=-1)
    flat = down[distance < max_distance]                                # near ground pixels
    near = np.zeros(len(rays), dtype=bool)
    near[flat] = True
    scale, distance = scale[distance < max_distance], distance[distance < max_distance]
    ray, cam = rays[flat], cam_of[flat]
    points = origin[flat] + scale[:, None] * ray

    # Ground footprint of one pixel: derivative of the ground point along image u and v,
    # d(point)/d(ray) = scale (I - ray e_z^T / ray_z), applied to d(ray)/du = R (1/fx, 0, 0).
    def footprint(axis: int) -> np.ndarray:
        step = (rig.cam_to_vehicle[:, :3, axis] / rig.K[:, axis, axis][:, None])[cam]
        return scale[:, None] * (step - ray * (step[:, 2:3] / ray[:, 2:3]))

    du, dv = footprint(0), footprint(1)
    len_u, len_v = np.linalg.norm(du, axis=-1), np.linalg.norm(dv, axis=-1)
    major = np.where((len_v >= len_u)[:, None], dv, du)
    major_len = np.maximum(np.maximum(len_u, len_v), 1e-9)
    spread = np.minimum(major_len, TAP_SPREAD_M)
    # The taps are spread / T apart along the long footprint axis; each tap's texel filters
    # the rest of it (major / T when the spread is not capped).
    texels = np.maximum(np.minimum(len_u, len_v), major_len - spread * (GROUND_TAPS - 1) / GROUND_TAPS)
    lod = np.clip(np.log2(np.maximum(texels, TEXEL_M) / TEXEL_M), 0.0, MAX_LOD - 1e-3)

    level = np.floor(lod).astype(np.int64)
    order = np.argsort(level, kind="stable")
    flat, level, lod, distance = flat[order], level[order], lod[order], distance[order]
    pts = points[order, :2]
    step = (major / major_len[:, None] * spread[:, None])[order, :2]
    offsets = (np.arange(GROUND_TAPS) + 0.5) / GROUND_TAPS - 0.5
    taps = pts[None] + offsets[:, None, None] * step[None]
    starts = np.searchsorted(level, np.arange(MAX_LOD + 1))

    # Level l is sampled by pixels of levels l - 1 and l; its window must hold their taps
    # plus one texel of bilinear neighbourhood.
    radius = np.max(np.linalg.norm(taps, axis=-1), axis=0)
    reach = np.zeros(MAX_LOD + 1)
    for lvl in range(MAX_LOD + 1):
        users = radius[starts[max(lvl - 1, 0)]:starts[min(lvl + 1, MAX_LOD)]]
        reach[lvl] = (users.max() if users.size else 0.0) + 2.0 * TEXEL_M * (1 << lvl)

    elevation = rays[:, 2] / np.linalg.norm(rays, axis=-1)
    return GroundRays(
        index=flat,
        taps=taps,
        starts=starts,
        blend=(lod - level).astype(np.float32)[:, None],
        distance=distance.astype(np.float32),
        beams=low_beams(pts[:, 0], pts[:, 1])[:, None],
        reach=reach,
        background=~near,
        elevation=elevation.astype(np.float32),
    )


_REMAP_COLS = 256      # remap maps are laid out this wide (OpenCV wants fewer than 32767 per side)


@dataclass(frozen=True)
class _LevelSampler:
    """The ground pixels that sample one mip level (fixed per rig).

    Pixels rays.index[start:stop] (groups level - 1 and level, contiguous since they are sorted
    by level) sample it with weight `weight` (already divided by the taps and by 255).
    """

    level: int
    start: int
    stop: int
    taps: np.ndarray         # (GROUND_TAPS * n padded to _REMAP_COLS, 1, 2) float32, tap-major
    weight: np.ndarray       # (n, 1) float32


def _level_samplers(rays: GroundRays) -> list[_LevelSampler]:
    """The pixels and blend weights of every mip level that some ground pixel samples."""
    out = []
    group = np.repeat(np.arange(MAX_LOD), np.diff(rays.starts))
    for lvl in range(MAX_LOD + 1):
        start, stop = rays.starts[max(lvl - 1, 0)], rays.starts[min(lvl + 1, MAX_LOD)]
        if start == stop:
            continue
        g, blend = group[start:stop], rays.blend[start:stop, 0]
        weight = np.where(g == lvl, 1.0 - blend, blend) / (GROUND_TAPS * 255.0)
        taps = rays.taps[:, start:stop].reshape(-1, 2)
        padded = np.zeros((-(-len(taps) // _REMAP_COLS) * _REMAP_COLS, 1, 2), dtype=np.float32)
        padded[:len(taps), 0] = taps
        out.append(_LevelSampler(lvl, int(start), int(stop), padded,
                                 weight.astype(np.float32)[:, None]))
    return out



class GroundClipmap:
    """The ground texture that a rig's near ground pixels sample: cached windows per mip level.

    Windows lie on a fixed lattice per level: a vehicle in lattice cell (i, j) samples the
    window of that cell, which holds the cell grown by the level's reach. A window depends
    only on its cell, so the picture depends only on the frame, never on what was rendered
    before. A cell side of twice the reach keeps the texels drawn per metre driven least.
    """

    def __init__(self, rays: GroundRays, seed: int):
        self._rays = rays
        self.seed = seed
        self._levels = _level_samplers(rays)
        texels = TEXEL_M * (1 << np.arange(MAX_LOD + 1))
        self._cell_texels = np.ceil(np.maximum(16.0, 2.0 * rays.reach) / texels).astype(int)
        self._pad_texels = np.ceil(rays.reach / texels).astype(int) + 1
        self._windows: list[OrderedDict[tuple[int, int], GroundWindow]] = [
            OrderedDict() for _ in range(MAX_LOD + 1)]
        self._paint: RoadPaint | None = None

    def _window(self, level: int, x: float, y: float) -> GroundWindow:
        """The window of `level` for a vehicle at world (x, y): its lattice cell's (cached)."""
        cells, pad = int(self._cell_texels[level]), int(self._pad_texels[level])
        side = cells * TEXEL_M * (1 << level)
        key = (int(np.floor(x / side)), int(np.floor(y / side)))
        cache = self._windows[level]
        window = cache.get(key)
        if window is None:
            origin = (key[0] * cells - pad, key[1] * cells - pad)
            window = build_window(self._paint, self.seed, level, origin, cells + 2 * pad)
            cache[key] = window
            if len(cache) > WINDOWS_PER_LEVEL:
                cache.popitem(last=False)
        else:
            cache.move_to_end(key)
        return window

    def sample(self, road: RoadGeometry, pose: np.ndarray) -> np.ndarray:
        """(M, 4) float32 ground albedo (RGB) and drivable weight for the near ground pixels."""
        if self._paint is None or self._paint.road is not road:
            self._paint = RoadPaint(road)
            for cache in self._windows:
                cache.clear()
        out = np.zeros((self._rays.index.size, 4), dtype=np.float32)
        x, y = pose[0, 3], pose[1, 3]
        for lvl in self._levels:
            win = self._window(lvl.level, x, y)
            # Vehicle-frame taps -> world -> texel coordinates of this level's window, one
            # affine map for all taps of all cameras, then one bilinear lookup.
            affine = np.empty((2, 3))
            affine[:, :2] = pose[:2, :2] / win.texel
            affine[:, 2] = (pose[:2, 3] - (win.x0 + TEXEL_M / 2, win.y0 + TEXEL_M / 2)) / win.texel
            coords = cv2.transform(lvl.taps, affine).reshape(-1, _REMAP_COLS, 2)
            px = cv2.remap(win.rgba, coords, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            px = px.reshape(-1, 4)[:GROUND_TAPS * lvl.weight.shape[0]].reshape(GROUND_TAPS, -1, 4)
            acc = px[0].astype(np.float32)
            for t in range(1, GROUND_TAPS):
                acc += px[t]
            acc *= lvl.weight
            out[lvl.start:lvl.stop] += acc
        return out
