"""Shading: light on the ground and on boxes, the details painted on vehicles and buildings, sky, rain.

All of it reads the lighting condition (a `Look`); none of it changes what is visible where.
"""

from __future__ import annotations

import cv2
import numpy as np

from coperc.sim.render.boxes import BODY_BOX, BUILDING_BOX, CABIN_BOX, Hits, Prims
from coperc.sim.render.looks import (
    GLASS_COLOUR,
    HEADLIGHT_COLOUR,
    LAMP_COLOUR,
    LIT_WINDOW_COLOUR,
    REAR_LAMP_COLOUR,
    ROOF_COLOUR,
    TAILLIGHT_COLOUR,
    TYRE_COLOUR,
    Look,
)

FLOOR_M = 3.2          # building storey height; windows repeat every WINDOW_PITCH_M along a wall
WINDOW_PITCH_M = 2.6


def _face_light(prims: Prims, look: Look, rain: float) -> np.ndarray:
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


def ground_light(look: Look, rain: float) -> np.ndarray:
    """(3,) light falling on flat ground."""
    sun = np.asarray(look.sun_dir) / np.linalg.norm(look.sun_dir)
    level = look.ambient + look.sun * (1.0 - 0.8 * rain) * max(sun[2], 0.0)
    return (level * np.asarray(look.tint)).astype(np.float32)


def _paint_body(idx: np.ndarray, hits: Hits, half: np.ndarray, look: Look,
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


def _paint_cabin(idx: np.ndarray, hits: Hits, half: np.ndarray, look: Look,
                 albedo: np.ndarray, glow: np.ndarray) -> None:
    """Cabins: windows all round, a frame of body colour around them, body-coloured roof."""
    face, local = hits.face[idx], hits.local[idx]
    along = np.where(face < 2, np.abs(local[:, 1]) / half[idx, 1], np.abs(local[:, 0]) / half[idx, 0])
    rise = local[:, 2] / half[idx, 2]
    albedo[idx[(face < 4) & (along < 0.88) & (rise > -0.75) & (rise < 0.8)]] = GLASS_COLOUR


def _paint_building(idx: np.ndarray, hits: Hits, half: np.ndarray, look: Look, keys: np.ndarray,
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


def shade_boxes(hits: Hits, prims: Prims, look: Look, rain: float,
                 beams: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Colour (n, 3) of each hit before haze, and which hits are lamps or lit windows (n,).

    beams: (n, 1) the CAV's own low-beam light reaching each hit, or None when they are off.
    """
    prim = hits.prim
    material = prims.material[prim]
    half = prims.half.astype(np.float32).take(prim, axis=0)
    albedo = prims.colour.take(prim, axis=0)
    glow = np.zeros_like(albedo)
    for kind in (BODY_BOX, CABIN_BOX, BUILDING_BOX):
        idx = np.nonzero(material == kind)[0]
        if idx.size == 0:
            continue
        if kind == BODY_BOX:
            _paint_body(idx, hits, half, look, albedo, glow)
        elif kind == CABIN_BOX:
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


def sky(elevation: np.ndarray, look: Look) -> np.ndarray:
    """(n, 3) sky colour by ray elevation sine: horizon colour at 0, zenith colour overhead."""
    mix = np.sqrt(np.clip(elevation / 0.6, 0.0, 1.0))[:, None]
    horizon, zenith = np.asarray(look.sky_horizon), np.asarray(look.sky_zenith)
    return (horizon + (zenith - horizon) * mix).astype(np.float32)


def rain_streaks(rng: np.random.Generator, count: int, width: int, height: int) -> np.ndarray:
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
