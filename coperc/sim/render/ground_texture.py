"""The ground texture: tileable asphalt and terrain materials, and road windows painted with them.

The texture is a clipmap: mip level l (TEXEL_M * 2^l per texel) is rasterised only over a small
window where pixels need that level (coperc.sim.render.ground picks the windows), so the near
ground is sharp, the far ground is filtered, and nothing is a raster of the whole road network
(highway lanes are 10 km long).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from coperc.sim.render.looks import PAINT_COLOUR, PAINT_WIDTH_M, smoothstep
from coperc.sim.road import RoadGeometry

TEXEL_M = 0.1          # finest ground texel; a lane marking is ~1.4 of them wide
MAX_LOD = 5            # coarsest ground level, 3.2 m texels (beyond ~50 m, mostly haze by then)
_SHIFT = 4             # OpenCV fixed-point bits for drawing the ground texture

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

    meadow = smoothstep(0.5 + 0.8 * _periodic_noise(rng, size, 70.0))[..., None]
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


class RoadPaint:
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
class GroundWindow:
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


def build_window(paint: RoadPaint, seed: int, level: int, origin: tuple[int, int],
                  size: int) -> GroundWindow:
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
    return GroundWindow(level, x0, y0, size, rgba)
