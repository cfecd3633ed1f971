"""What the camera images look like: lighting palettes, surface colours, haze and the CAV's own beams.

Appearance is kept apart from the geometry (ground, boxes) so that a look can change without
touching what is visible where.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def smoothstep(x: np.ndarray) -> np.ndarray:
    """Smooth 0 .. 1 ramp of x over [0, 1] (zero slope at both ends), clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def haze_weight(distance: np.ndarray, max_distance: float, rain: float) -> np.ndarray:
    """0 (clear) .. 1 (pure haze) by distance; exactly 1 from max_distance on, sooner in rain."""
    start = max_distance * (0.45 - 0.25 * rain)
    end = max_distance * (1.0 - 0.3 * rain)
    return smoothstep((distance - start) / (end - start)).astype(np.float32)


def low_beams(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Light of the vehicle's own low beams at vehicle-frame points (x, y)."""
    forward = x - 2.3  # roughly the front bumper of a 5 m car
    reach = np.hypot(forward, y)
    beam = np.exp(-(np.arctan2(y, np.maximum(forward, 1e-3)) / 0.45) ** 2)
    return (2.2 * beam * smoothstep(forward / 1.5) / (1.0 + (reach / 14.0) ** 2)).astype(np.float32)
