"""RGB camera images of a world frame, as one connected vehicle's rig sees it.

Two kinds of geometry, both exact for a pinhole camera:

* The ground (z = 0) is flat and the cameras are rigid on the vehicle, so the vehicle-frame
  ground point of every pixel is fixed: it is computed once per camera, and each frame only
  moves those points into the world and samples a ground texture there (cv2.remap). The texture
  is a clipmap: mip level l (TEXEL_M * 2^l per texel) is rasterised only over the small window
  around the vehicle where pixels need that level, so the near ground is sharp, the far ground
  is filtered, nothing is a raster of the whole road network (highway lanes are 10 km long).
  Windows sit on a fixed lattice per level and are cached: a vehicle in a lattice cell samples
  that cell's window, so a picture is a function of the frame alone, never of what was rendered
  before (a dataset exported with a stride matches a fresh render of the same frame).
* Vehicles and buildings are boxes, ray cast pixel by pixel, but only inside each box's
  projected screen rectangle (computed after clipping the box at the near plane, so boxes partly
  behind the camera are right) and in one vectorised pass for all cameras and boxes. The
  nearest hit wins, so whatever a building or a vehicle hides is absent from the image and from
  `vehicle_ids`.

Appearance (materials, lighting, haze, rain, sensor noise) is kept apart from the geometry, in
the "looks", "materials" and "shading" sections. All randomness is seeded by the renderer's
seed, the frame index and the vehicle id, so a dataset export is reproducible.
"""

from __future__ import annotations

import zlib
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from coperc.geometry import invert
from coperc.sim.camera import CameraRig
from coperc.sim.road import RoadGeometry
from coperc.sim.world import WorldFrame

TEXEL_M = 0.1          # finest ground texel; a lane marking is ~1.4 of them wide
MAX_LOD = 5            # coarsest ground level, 3.2 m texels (beyond ~50 m, mostly haze by then)
GROUND_TAPS = 2        # texture samples per pixel along its long ground footprint (anti-aliasing)
TAP_SPREAD_M = 4.0     # the taps of a pixel spread at most this far; the mip level does the rest
NEAR_M = 0.05          # near clipping plane (camera depth, metres)
WINDOWS_PER_LEVEL = 16  # cached ground windows per level, enough for every CAV of a scenario

BODY_TOP_M = 0.95      # car body height; the cabin sits on top, up to VehicleState.height
CABIN_LENGTH = 0.52    # cabin length / vehicle length
CABIN_WIDTH = 0.86     # cabin width / vehicle width
CABIN_SHIFT = -0.06    # cabin centre behind the vehicle centre, in vehicle lengths
FLOOR_M = 3.2          # building storey height; windows repeat every WINDOW_PITCH_M along a wall
WINDOW_PITCH_M = 2.6

BODY, CABIN, BUILDING = 0, 1, 2
_SHIFT = 4             # OpenCV fixed-point bits for drawing the ground texture


# What each pixel of a camera sees (RenderedViews.surface); "lane" is added from the BEV lane
# raster by coperc.sim.sensors (pixel_labels), which knows the grid.
PIXEL_CLASSES = ("other", "road", "lane", "vehicle", "building")  # other: sky, terrain, beyond range
OTHER, ROAD, LANE, VEHICLE, BUILDING = range(len(PIXEL_CLASSES))


@dataclass(frozen=True)
class RenderedViews:
    """One CAV's camera images at one frame, and what each pixel shows.

    images: (Ncam, H, W, 3) uint8 RGB. vehicle_ids: (Ncam, H, W) int32, the coperc vehicle_id
    visible at each pixel centre, -1 where ground, sky or a building is seen. depth: (Ncam, H, W)
    float32, camera-frame z of the surface seen (metres), 0 where nothing lies within the
    renderer's max_distance (sky, far ground). surface: (Ncam, H, W) uint8 index into
    PIXEL_CLASSES: OTHER, ROAD (drivable ground), VEHICLE or BUILDING.
    """

    images: np.ndarray
    vehicle_ids: np.ndarray
    depth: np.ndarray
    surface: np.ndarray


# --- looks: lighting palettes ------------------------------------------------------------------

@dataclass(frozen=True)
class Look:
    """Colours and light of one lighting condition (RGB in [0, 1])."""

    sky_zenith: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]   # also the haze colour distant things fade into
    ambient: float                            # light from the whole sky
    sun: float                                # direct light, scaled by the surface's n . sun_dir
    sun_dir: tuple[float, float, float]       # towards the sun, world frame (normalised on use)
    tint: tuple[float, float, float]          # colour of the light
    noise: float                              # sensor noise standard deviation
    lamps: bool                               # head and tail lights, lit windows
    beams: float                              # strength of the CAV's own low beams on what they reach


LOOKS = {
    "day": Look((0.36, 0.56, 0.86), (0.78, 0.85, 0.93), 0.50, 0.55, (-0.45, -0.35, 0.82),
                (1.0, 1.0, 0.98), 0.010, False, 0.0),
    "dusk": Look((0.24, 0.22, 0.42), (0.96, 0.58, 0.32), 0.30, 0.40, (0.85, 0.25, 0.18),
                 (1.05, 0.78, 0.58), 0.016, True, 0.25),
    "night": Look((0.008, 0.010, 0.030), (0.05, 0.05, 0.08), 0.07, 0.0, (0.0, 0.0, 1.0),
                  (0.75, 0.82, 1.0), 0.028, True, 1.0),
}

HEADLIGHT_COLOUR = np.array([1.0, 0.95, 0.82], dtype=np.float32)
TAILLIGHT_COLOUR = np.array([0.95, 0.08, 0.05], dtype=np.float32)
LIT_WINDOW_COLOUR = np.array([0.95, 0.78, 0.45], dtype=np.float32)
GLASS_COLOUR = np.array([0.10, 0.12, 0.16], dtype=np.float32)
TYRE_COLOUR = np.array([0.06, 0.06, 0.065], dtype=np.float32)
LAMP_COLOUR = np.array([0.85, 0.85, 0.80], dtype=np.float32)
REAR_LAMP_COLOUR = np.array([0.55, 0.06, 0.05], dtype=np.float32)
PAINT_COLOUR = np.array([0.90, 0.90, 0.86], dtype=np.float32)
PAINT_WIDTH_M = 0.15
BUILDING_COLOURS = np.array([  # concrete, brick, sandstone, dark grey, pale render
    (0.60, 0.60, 0.58), (0.55, 0.33, 0.24), (0.70, 0.63, 0.50), (0.38, 0.38, 0.40),
    (0.78, 0.76, 0.70)], dtype=np.float32)
ROOF_COLOUR = np.array([0.30, 0.30, 0.31], dtype=np.float32)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _haze_weight(distance: np.ndarray, max_distance: float, rain: float) -> np.ndarray:
    """0 (clear) .. 1 (pure haze) by distance; exactly 1 from max_distance on, sooner in rain."""
    start = max_distance * (0.45 - 0.25 * rain)
    end = max_distance * (1.0 - 0.3 * rain)
    return _smoothstep((distance - start) / (end - start)).astype(np.float32)


def _low_beams(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Light of the vehicle's own low beams at vehicle-frame points (x, y)."""
    forward = x - 2.3  # roughly the front bumper of a 5 m car
    reach = np.hypot(forward, y)
    beam = np.exp(-(np.arctan2(y, np.maximum(forward, 1e-3)) / 0.45) ** 2)
    return (2.2 * beam * _smoothstep(forward / 1.5) / (1.0 + (reach / 14.0) ** 2)).astype(np.float32)


# --- materials: the ground texture -------------------------------------------------------------

MATERIAL_TILE = 1024   # finest texels; the material textures repeat every 102.4 m


def _periodic_noise(rng: np.random.Generator, size: int, sigma: float) -> np.ndarray:
    """Tileable Gaussian-filtered noise (size, size), zero mean, unit deviation; sigma in texels."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    spectrum = np.fft.rfft2(white) * np.exp(-2.0 * (np.pi * sigma) ** 2 * (fx ** 2 + fy ** 2))
    out = np.fft.irfft2(spectrum, s=(size, size))
    return ((out - out.mean()) / out.std()).astype(np.float32)


@lru_cache(maxsize=4)
def _material_levels(seed: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Per ground level, tileable (asphalt, terrain) RGB float32 textures.

    Level l is level 0 pyrDown'ed l times: its texel k has its centre at (2^l k + 0.5) TEXEL_M
    within the tile, the convention every ground window follows.
    """
    rng = np.random.default_rng([seed, 0x7E47])
    size = MATERIAL_TILE
    grain = _periodic_noise(rng, size, 0.6)
    blotch = _periodic_noise(rng, size, 12.0)
    patch = _periodic_noise(rng, size, 90.0)
    lum = 0.30 + 0.030 * grain + 0.022 * blotch + 0.035 * patch
    asphalt = lum[..., None] * np.array([1.0, 1.0, 1.05], dtype=np.float32)

    meadow = _smoothstep(0.5 + 0.8 * _periodic_noise(rng, size, 70.0))[..., None]
    grass = np.array([0.27, 0.40, 0.16], dtype=np.float32)
    dirt = np.array([0.45, 0.38, 0.27], dtype=np.float32)
    tufts = (0.05 * _periodic_noise(rng, size, 3.0) + 0.03 * grain)[..., None]
    terrain = dirt + (grass - dirt) * meadow + tufts

    levels = [(asphalt, terrain)]
    for _ in range(MAX_LOD):
        # Wrap-around borders keep the coarser tiles tileable.
        levels.append(tuple(cv2.pyrDown(cv2.copyMakeBorder(t, 4, 4, 4, 4, cv2.BORDER_WRAP))[2:-2, 2:-2]
                            for t in levels[-1]))
    for pair in levels:
        for t in pair:
            t.flags.writeable = False
    return tuple(levels)


def _tiled(tile: np.ndarray, origin: tuple[int, int], size: int) -> np.ndarray:
    """A size x size crop of the infinitely repeated `tile`, starting at tile texel `origin` (x, y)."""
    period = tile.shape[0]
    r0, c0 = origin[1] % period, origin[0] % period
    if r0 + size <= period and c0 + size <= period:
        return tile[r0:r0 + size, c0:c0 + size].copy()
    rows = (r0 + np.arange(size)) % period
    cols = (c0 + np.arange(size)) % period
    return tile.take(rows, axis=0).take(cols, axis=1)


class _RoadPaint:
    """A road's drivable polygons and painted marking segments, with bounds for fast culling."""

    def __init__(self, road: RoadGeometry):
        self.road = road
        self.polygons = list(road.drivable)
        self.segments = [seg for line in road.lane_lines for seg in line.painted_segments()]
        bounds = lambda items: np.array(  # noqa: E731
            [[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in items]).reshape(-1, 4)
        self.polygon_bounds = bounds(self.polygons)
        self.segment_bounds = bounds(self.segments)


@dataclass(frozen=True)
class _GroundWindow:
    """One ground level over a square world window: RGBA uint8, A = 255 on the drivable area.

    Texel (row r, col c) has its centre at world (x0 + 2^l c TEXEL_M + TEXEL_M / 2,
    y0 + 2^l r TEXEL_M + TEXEL_M / 2), pyrDown's convention, so all levels line up.
    """

    level: int
    x0: float
    y0: float
    size: int
    rgba: np.ndarray

    @property
    def texel(self) -> float:
        """Texel size in metres."""
        return TEXEL_M * (1 << self.level)


def _build_window(paint: _RoadPaint, seed: int, level: int, origin: tuple[int, int],
                  size: int) -> _GroundWindow:
    """Rasterise asphalt, lane markings and terrain of one level over `size` texels from `origin`.

    origin: the window's first texel (column, row) on the level's world texel lattice. The
    result depends on nothing else, so a window is the same whenever it is built.
    """
    texel = TEXEL_M * (1 << level)
    ox, oy = origin
    x0, y0 = ox * texel, oy * texel
    x1, y1 = x0 + size * texel, y0 + size * texel

    def overlapping(bounds: np.ndarray) -> np.ndarray:
        return np.nonzero((bounds[:, 2] >= x0 - 1) & (bounds[:, 0] <= x1 + 1)
                          & (bounds[:, 3] >= y0 - 1) & (bounds[:, 1] <= y1 + 1))[0]

    def to_px(points: np.ndarray) -> np.ndarray:
        px = (points - (x0 + TEXEL_M / 2, y0 + TEXEL_M / 2)) / texel
        return np.round(px * (1 << _SHIFT)).astype(np.int32)

    asphalt_tile, terrain_tile = _material_levels(seed)[level]
    road = np.zeros((size, size), dtype=np.uint8)
    for i in overlapping(paint.polygon_bounds):  # one call each: fillPoly is even-odd on overlaps
        cv2.fillPoly(road, [to_px(paint.polygons[i])], 255, cv2.LINE_AA, _SHIFT)
    marks = np.zeros((size, size), dtype=np.uint8)
    segments = [to_px(paint.segments[i]) for i in overlapping(paint.segment_bounds)]
    if segments:
        cv2.polylines(marks, segments, False, 255, 1, cv2.LINE_AA, _SHIFT)

    on_road = road[..., None].astype(np.float32) / 255.0
    albedo = _tiled(terrain_tile, (ox, oy), size)
    asphalt = _tiled(asphalt_tile, (ox, oy), size)
    asphalt -= albedo
    asphalt *= on_road
    albedo += asphalt
    # An anti-aliased 1-texel line covers ~1.37 texels across; scale it to the paint's width
    # so that every level shows the marking with the same average brightness.
    paint_cover = marks[..., None].astype(np.float32) * (min(1.0, PAINT_WIDTH_M / (1.37 * texel)) / 255.0)
    paint = np.subtract(PAINT_COLOUR, albedo)
    paint *= paint_cover
    albedo += paint
    albedo *= 255.0
    albedo += 0.5
    rgba = np.empty((size, size, 4), dtype=np.uint8)
    rgba[..., :3] = np.clip(albedo, 0, 255, out=albedo)
    rgba[..., 3] = road
    return _GroundWindow(level, x0, y0, size, rgba)


# --- geometry: fixed per camera ----------------------------------------------------------------

@dataclass(frozen=True)
class _GroundRays:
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


def _ground_rays(rig: CameraRig, max_distance: float) -> _GroundRays:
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
    return _GroundRays(
        index=flat,
        taps=taps,
        starts=starts,
        blend=(lod - level).astype(np.float32)[:, None],
        distance=distance.astype(np.float32),
        beams=_low_beams(pts[:, 0], pts[:, 1])[:, None],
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


def _level_samplers(rays: _GroundRays) -> list[_LevelSampler]:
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


# --- geometry: boxes ---------------------------------------------------------------------------

# Corner signs of a unit box and its 12 edges (pairs of corner indices).
_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if np.sum(_CORNERS[a] != _CORNERS[b]) == 1])


@dataclass(frozen=True)
class _Prims:
    """Upright boxes to ray cast, world frame: centre (P, 3), yaw (P,), half sizes (P, 3)."""

    centre: np.ndarray
    yaw: np.ndarray
    half: np.ndarray
    material: np.ndarray     # (P,) BODY, CABIN or BUILDING
    colour: np.ndarray       # (P, 3) float32 base colour
    vehicle_id: np.ndarray   # (P,) int32, -1 for buildings
    key: np.ndarray          # (P,) float32, a stable per-box number for window patterns


def _scene_prims(frame: WorldFrame, cav_id: int, reach: float) -> _Prims:
    """The boxes of every vehicle (body + cabin) but the CAV itself and every occluder in reach."""
    me = frame.vehicle(cav_id)
    rows = []  # (x, y, z, yaw, half_l, half_w, half_h, material, r, g, b, vehicle_id, key)
    for v in frame.vehicles:
        if v.vehicle_id == cav_id or np.hypot(v.x - me.x, v.y - me.y) - v.length > reach:
            continue
        r, g, b = (c / 255.0 for c in v.colour)
        body = min(BODY_TOP_M, v.height)
        rows.append((v.x, v.y, body / 2, v.yaw, v.length / 2, v.width / 2, body / 2, BODY,
                     r, g, b, v.vehicle_id, 0.0))
        if v.height > body:
            shift = CABIN_SHIFT * v.length
            rows.append((v.x + shift * np.cos(v.yaw), v.y + shift * np.sin(v.yaw),
                         (body + v.height) / 2, v.yaw, CABIN_LENGTH * v.length / 2,
                         CABIN_WIDTH * v.width / 2, (v.height - body) / 2, CABIN,
                         r, g, b, v.vehicle_id, 0.0))
    for o in frame.occluders:
        if np.hypot(o.x - me.x, o.y - me.y) - np.hypot(o.length, o.width) / 2 > reach:
            continue
        # A stable hash of the footprint picks the facade colour and which windows are lit.
        key = zlib.crc32(np.round([o.x, o.y, o.length, o.width], 2).tobytes())
        colour = BUILDING_COLOURS[key % len(BUILDING_COLOURS)]
        rows.append((o.x, o.y, o.height / 2, o.yaw, o.length / 2, o.width / 2, o.height / 2,
                     BUILDING, *colour, -1, float(key % 9973)))
    table = np.array(rows, dtype=np.float64).reshape(-1, 13)
    return _Prims(
        centre=table[:, 0:3], yaw=table[:, 3], half=table[:, 4:7],
        material=table[:, 7].astype(np.int64), colour=table[:, 8:11].astype(np.float32),
        vehicle_id=table[:, 11].astype(np.int32), key=table[:, 12].astype(np.float32))


@dataclass(frozen=True)
class _Hits:
    """The visible box surface at each pixel where a box is nearest (one entry per pixel)."""

    pixel: np.ndarray        # (n,) flat pixel index
    prim: np.ndarray         # (n,) index into the _Prims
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


def _cast_boxes(prims: _Prims, cam_to_world: np.ndarray, k: np.ndarray, width: int,
                height: int) -> _Hits:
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
    return _Hits(pixel[win], prim_idx[owner_pair], depth, face, local)


def _no_hits() -> _Hits:
    none = np.zeros(0, dtype=np.int64)
    return _Hits(none, none, np.zeros(0, np.float32), none, np.zeros((0, 3), np.float32))


# --- shading -----------------------------------------------------------------------------------

def _face_light(prims: _Prims, look: Look, rain: float) -> np.ndarray:
    """(P, 6, 3) light falling on each face of each box: sky, sun and the light's colour."""
    forward = np.stack([np.cos(prims.yaw), np.sin(prims.yaw)], axis=-1)   # box +x in the world
    normals = np.zeros((len(prims.yaw), 6, 3))
    normals[:, 0, :2], normals[:, 1, :2] = forward, -forward
    normals[:, 2, :2] = np.stack([-forward[:, 1], forward[:, 0]], axis=-1)
    normals[:, 3, :2] = -normals[:, 2, :2]
    normals[:, 4, 2], normals[:, 5, 2] = 1.0, -1.0
    sun = np.asarray(look.sun_dir) / np.linalg.norm(look.sun_dir)
    # Sky light is strongest from above and a little stronger from one side, so that walls
    # facing away from the sun still differ from each other.
    sky = look.ambient * (0.78 + 0.22 * normals[..., 2] + 0.08 * (normals @ np.array([0.6, -0.8, 0.0])))
    direct = look.sun * (1.0 - 0.8 * rain) * np.clip(normals @ sun, 0.0, None)
    return ((sky + direct)[..., None] * np.asarray(look.tint)).astype(np.float32)


def _ground_light(look: Look, rain: float) -> np.ndarray:
    """(3,) light falling on flat ground."""
    sun = np.asarray(look.sun_dir) / np.linalg.norm(look.sun_dir)
    level = look.ambient + look.sun * (1.0 - 0.8 * rain) * max(sun[2], 0.0)
    return (level * np.asarray(look.tint)).astype(np.float32)


def _paint_body(idx: np.ndarray, hits: _Hits, half: np.ndarray, look: Look,
                albedo: np.ndarray, glow: np.ndarray) -> None:
    """Car bodies: dark tyres and bumpers low down, head and tail lights at the ends."""
    height = hits.local[idx, 2] + half[idx, 2]              # above the ground: bodies stand on it
    albedo[idx[height < 0.32]] = TYRE_COLOUR
    lateral = np.abs(hits.local[idx, 1]) / half[idx, 1]
    lamp = (height > 0.55) & (height < 0.78) & (lateral > 0.45) & (lateral < 0.9)
    front, rear = idx[lamp & (hits.face[idx] == 0)], idx[lamp & (hits.face[idx] == 1)]
    albedo[front], albedo[rear] = LAMP_COLOUR, REAR_LAMP_COLOUR
    if look.lamps:
        glow[front], glow[rear] = HEADLIGHT_COLOUR * 1.6, TAILLIGHT_COLOUR * 1.1


def _paint_cabin(idx: np.ndarray, hits: _Hits, half: np.ndarray, look: Look,
                 albedo: np.ndarray, glow: np.ndarray) -> None:
    """Cabins: windows all round, a frame of body colour around them, body-coloured roof."""
    face, local = hits.face[idx], hits.local[idx]
    along = np.where(face < 2, np.abs(local[:, 1]) / half[idx, 1], np.abs(local[:, 0]) / half[idx, 0])
    rise = local[:, 2] / half[idx, 2]
    albedo[idx[(face < 4) & (along < 0.88) & (rise > -0.75) & (rise < 0.8)]] = GLASS_COLOUR


def _paint_building(idx: np.ndarray, hits: _Hits, half: np.ndarray, look: Look, keys: np.ndarray,
                    albedo: np.ndarray, glow: np.ndarray) -> None:
    """Buildings: storeys of windows on the walls (some lit after dark), a flat dark roof."""
    face, local, h = hits.face[idx], hits.local[idx], half[idx]
    along_y = face < 2
    wall_u = np.where(along_y, local[:, 1] + h[:, 1], local[:, 0] + h[:, 0])
    height = local[:, 2] + h[:, 2]
    # Wall and height coordinates are >= 0 on a box standing on the ground: mod by floor.
    storey = np.floor(height * np.float32(1.0 / FLOOR_M))
    bay = np.floor(wall_u * np.float32(1.0 / WINDOW_PITCH_M))
    in_storey = height - storey * np.float32(FLOOR_M)
    in_bay = wall_u - bay * np.float32(WINDOW_PITCH_M)
    window = ((face < 4) & (in_storey > 0.9) & (in_storey < 2.4) & (in_bay > 0.6) & (in_bay < 2.0)
              & (height < 2 * h[:, 2] - 0.5) & (2 * h[:, 2] > FLOOR_M))
    albedo[idx[window]] = GLASS_COLOUR * 1.3
    albedo[idx[face == 4]] = ROOF_COLOUR
    if look.lamps:
        # A hash of (building, face, storey, bay) decides which rooms have their lights on.
        w = np.nonzero(window)[0]
        cell = (keys[idx[w]] * 0.37 + face[w] * 7.1 + storey[w] * 13.7 + bay[w] * 3.3)
        lit = w[np.mod(np.sin(cell) * 43758.55, 1.0) > 0.55]
        glow[idx[lit]] = LIT_WINDOW_COLOUR * 0.9


def _shade_boxes(hits: _Hits, prims: _Prims, look: Look, rain: float,
                 beams: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Colour (n, 3) of each hit before haze, and which hits are lamps or lit windows (n,).

    beams: (n, 1) the CAV's own low-beam light reaching each hit, or None when they are off.
    """
    prim = hits.prim
    material = prims.material[prim]
    half = prims.half.astype(np.float32).take(prim, axis=0)
    albedo = prims.colour.take(prim, axis=0)
    glow = np.zeros_like(albedo)
    for kind in (BODY, CABIN, BUILDING):
        idx = np.nonzero(material == kind)[0]
        if idx.size == 0:
            continue
        if kind == BODY:
            _paint_body(idx, hits, half, look, albedo, glow)
        elif kind == CABIN:
            _paint_cabin(idx, hits, half, look, albedo, glow)
        else:
            _paint_building(idx, hits, half, look, prims.key[prim], albedo, glow)
    light = _face_light(prims, look, rain).reshape(-1, 3).take(prim * 6 + hits.face, axis=0)
    if beams is not None:
        light += beams * (hits.face < 4)[:, None] * HEADLIGHT_COLOUR
    albedo *= light
    glowing = glow.any(axis=-1) if look.lamps else np.zeros(len(prim), dtype=bool)
    if look.lamps:
        albedo += glow
    return albedo, glowing


def _sky(elevation: np.ndarray, look: Look) -> np.ndarray:
    """(n, 3) sky colour by ray elevation sine: horizon colour at 0, zenith colour overhead."""
    mix = np.sqrt(np.clip(elevation / 0.6, 0.0, 1.0))[:, None]
    horizon, zenith = np.asarray(look.sky_horizon), np.asarray(look.sky_zenith)
    return (horizon + (zenith - horizon) * mix).astype(np.float32)


def _rain_streaks(rng: np.random.Generator, count: int, width: int, height: int) -> np.ndarray:
    """(count, H, W) float32: streak pixels hold a value in (0, 1], the rest 0.

    A frame with rain intensity r shows the streaks whose value is below r, so heavier rain
    shows more of them without drawing anything per frame.
    """
    bank = np.zeros((count, height, width), dtype=np.float32)
    for image in bank:
        for _ in range(int(0.006 * width * height)):
            x, y = rng.uniform(0, width), rng.uniform(-0.1 * height, height)
            length = rng.uniform(0.03, 0.08) * height
            slant = rng.normal(0.18, 0.04)
            end = (x + slant * length, y + length)
            cv2.line(image, (int(x * 16), int(y * 16)), (int(end[0] * 16), int(end[1] * 16)),
                     float(rng.uniform(0.02, 1.0)), 1, cv2.LINE_8, 4)
    return bank


# --- the renderer ------------------------------------------------------------------------------

class Renderer:
    """Renders a CAV's camera rig: images and per-pixel vehicle ids.

    One renderer serves every CAV of a scenario; it caches ground windows (shared by CAVs whose
    surroundings they cover) and per-camera ray tables.
    """

    def __init__(self, rig: CameraRig, max_distance: float, seed: int):
        self.rig = rig
        self.max_distance = float(max_distance)
        self.seed = int(seed)
        self._rays = _ground_rays(rig, self.max_distance)
        self._levels = _level_samplers(self._rays)
        # Windows lie on a fixed lattice per level: a vehicle in lattice cell (i, j) samples the
        # window of that cell, which holds the cell grown by the level's reach. A window depends
        # only on its cell, so the picture depends only on the frame, never on what was rendered
        # before. A cell side of twice the reach keeps the texels drawn per metre driven least.
        texels = TEXEL_M * (1 << np.arange(MAX_LOD + 1))
        self._cell_texels = np.ceil(np.maximum(16.0, 2.0 * self._rays.reach) / texels).astype(int)
        self._pad_texels = np.ceil(self._rays.reach / texels).astype(int) + 1
        self._windows: list[OrderedDict[tuple[int, int], _GroundWindow]] = [
            OrderedDict() for _ in range(MAX_LOD + 1)]
        self._paint: _RoadPaint | None = None
        self._backgrounds: dict[str, np.ndarray] = {}
        self._terms: dict[tuple[str, float], tuple] = {}
        rays = rig.pixel_rays()
        self._ray_length = np.linalg.norm(rays, axis=-1).reshape(-1).astype(np.float32)
        self._vignette = (0.65 + 0.35 / self._ray_length ** 3)[:, None]   # softened cos^3 fall-off
        rng = np.random.default_rng([self.seed, 0x5E75])
        self._noise = rng.standard_normal(self._ray_length.size * 3 + 4096).astype(np.float32)
        self._streaks = _rain_streaks(rng, 8, rig.width, rig.height)

    def render(self, frame: WorldFrame, cav_id: int) -> RenderedViews:
        """Render every camera of the CAV `cav_id` (KeyError if it is not in the frame)."""
        rig, rays = self.rig, self._rays
        look_name = frame.appearance.lighting
        look = LOOKS[look_name]
        rain = float(frame.appearance.rain)
        rng = np.random.default_rng([self.seed, frame.index % 2**32, cav_id % 2**32])
        pose = frame.vehicle(cav_id).pose()
        haze = np.asarray(look.sky_horizon, dtype=np.float32)
        image = self._background(look_name).copy()

        # Ground: texture at the fixed vehicle-frame ground points of the pixels, lit and hazed
        # with terms fixed per look and rain: lit = albedo (A - road D) + road C + B.
        ground = self._sample_ground(frame.road, pose)
        depth = np.zeros(image.shape[0], dtype=np.float32)
        surface = np.full(image.shape[0], OTHER, dtype=np.uint8)
        depth[rays.index] = rays.distance / self._ray_length[rays.index]
        surface[rays.index] = np.where(ground[:, 3] >= 0.5, ROAD, OTHER)
        a, b, c, d = self._ground_terms(look_name, rain)
        albedo, road = ground[:, :3], ground[:, 3:]
        if c is None:
            lit = albedo * a
        else:
            lit = albedo * (a - road * d)
            lit += road * c
        lit += b
        image[rays.index] = lit

        # Boxes: the nearest surface per pixel, shaded, under the same haze.
        cam_to_world = pose @ rig.cam_to_vehicle
        prims = _scene_prims(frame, cav_id, self.max_distance)
        hits = _cast_boxes(prims, cam_to_world, rig.K, rig.width, rig.height)
        distance = hits.depth * self._ray_length[hits.pixel]
        beams = look.beams * self._beams_at(hits, prims, pose)[:, None] if look.beams else None
        colour, glowing = _shade_boxes(hits, prims, look, rain, beams)
        fade = _haze_weight(distance, self.max_distance, rain)
        fade[glowing] *= 0.5                              # lamps shine through the haze
        colour += (haze - colour) * fade[:, None]
        image[hits.pixel] = colour
        ids = np.full(image.shape[0], -1, dtype=np.int32)
        # Beyond max_distance a box is pure haze: nothing is visible there.
        near = distance < self.max_distance
        ids[hits.pixel] = np.where(near, prims.vehicle_id[hits.prim], -1)
        depth[hits.pixel] = np.where(near, hits.depth, 0.0)
        is_vehicle = prims.vehicle_id[hits.prim] >= 0
        surface[hits.pixel] = np.where(near, np.where(is_vehicle, VEHICLE, BUILDING), OTHER)

        images = self._camera_effects(image, look, rain, rng)
        shape = (rig.count, rig.height, rig.width)
        return RenderedViews(images=images, vehicle_ids=ids.reshape(shape), depth=depth.reshape(shape),
                             surface=surface.reshape(shape))

    # --- ground ----------------------------------------------------------------------------

    def _window(self, level: int, x: float, y: float) -> _GroundWindow:
        """The window of `level` for a vehicle at world (x, y): its lattice cell's (cached)."""
        cells, pad = int(self._cell_texels[level]), int(self._pad_texels[level])
        side = cells * TEXEL_M * (1 << level)
        key = (int(np.floor(x / side)), int(np.floor(y / side)))
        cache = self._windows[level]
        window = cache.get(key)
        if window is None:
            origin = (key[0] * cells - pad, key[1] * cells - pad)
            window = _build_window(self._paint, self.seed, level, origin, cells + 2 * pad)
            cache[key] = window
            if len(cache) > WINDOWS_PER_LEVEL:
                cache.popitem(last=False)
        else:
            cache.move_to_end(key)
        return window

    def _sample_ground(self, road: RoadGeometry, pose: np.ndarray) -> np.ndarray:
        """(M, 4) float32 ground albedo (RGB) and drivable weight for the near ground pixels."""
        if self._paint is None or self._paint.road is not road:
            self._paint = _RoadPaint(road)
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

    def _ground_terms(self, look_name: str, rain: float) -> tuple:
        """Per ground pixel light and haze terms (A, B, C, D) of a look and rain, cached.

        A: (M, 3) light on dry ground, times haze transmission; B: (M, 3) haze in-scatter;
        C, D: (M, 3) the wet asphalt's sky reflection and darkening, None without rain.
        """
        key = (look_name, rain)
        if key not in self._terms:
            if len(self._terms) > 8:
                self._terms.clear()
            look, rays = LOOKS[look_name], self._rays
            haze = np.asarray(look.sky_horizon, dtype=np.float32)
            fade = _haze_weight(rays.distance, self.max_distance, rain)[:, None]
            light = np.broadcast_to(_ground_light(look, rain), (rays.index.size, 3))
            if look.beams:
                light = light + (look.beams * rays.beams) * HEADLIGHT_COLOUR
            a = (light * (1.0 - fade)).astype(np.float32)
            b = (haze * fade).astype(np.float32)
            c = d = None
            if rain:   # wet asphalt is darker and mirrors a little sky
                c = ((0.12 * rain) * haze * (1.0 - fade)).astype(np.float32)
                d = ((0.45 * rain) * a).astype(np.float32)
            self._terms[key] = (a, b, c, d)
        return self._terms[key]

    def _background(self, look_name: str) -> np.ndarray:
        """(Ncam * H * W, 3) sky above the horizon and haze on ground beyond max_distance."""
        if look_name not in self._backgrounds:
            self._backgrounds[look_name] = _sky(self._rays.elevation, LOOKS[look_name])
        return self._backgrounds[look_name]

    # --- helpers ---------------------------------------------------------------------------

    @staticmethod
    def _beams_at(hits: _Hits, prims: _Prims, pose: np.ndarray) -> np.ndarray:
        """(n,) own low-beam light at the box hits (from their position in the vehicle frame)."""
        yaw = prims.yaw[hits.prim]
        c, s = np.cos(yaw), np.sin(yaw)
        wx = prims.centre[hits.prim, 0] + c * hits.local[:, 0] - s * hits.local[:, 1] - pose[0, 3]
        wy = prims.centre[hits.prim, 1] + s * hits.local[:, 0] + c * hits.local[:, 1] - pose[1, 3]
        return _low_beams(pose[0, 0] * wx + pose[1, 0] * wy, pose[0, 1] * wx + pose[1, 1] * wy)

    def _camera_effects(self, image: np.ndarray, look: Look, rain: float,
                        rng: np.random.Generator) -> np.ndarray:
        """Vignetting, rain (grey veil, blur, streaks), exposure jitter and sensor noise; to uint8."""
        rig = self.rig
        image *= self._vignette * np.float32(rng.uniform(0.96, 1.04))
        image = image.reshape(rig.count, rig.height, rig.width, 3)
        if rain > 0:
            haze = np.asarray(look.sky_horizon, dtype=np.float32)
            veil = haze + (haze.mean() - haze) * 0.7      # rain turns the haze grey
            image += (veil - image) * np.float32(0.35 * rain)
            streak_colour = veil * 0.5 + 0.3 * max(2.0 * look.ambient, 0.2)
            for cam in range(rig.count):
                blurred = cv2.GaussianBlur(image[cam], (0, 0), 0.5 + 0.6 * rain)
                streaks = self._streaks[rng.integers(len(self._streaks))]
                mask = (streaks > 0) & (streaks <= rain)
                blurred[mask] += (streak_colour - blurred[mask]) * 0.3
                image[cam] = blurred
        start = rng.integers(4096)
        # Noise, then to 0..255 with rounding, in place: out = clip(255 (image + noise) + 0.5).
        noise = np.multiply(self._noise[start:start + image.size].reshape(image.shape),
                            np.float32(255.0 * look.noise * (1.0 + rain)))
        image *= np.float32(255.0)
        image += noise
        image += np.float32(0.5)
        return np.clip(image, 0, 255, out=image).astype(np.uint8)
