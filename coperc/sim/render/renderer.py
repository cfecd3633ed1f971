"""The renderer: one CAV's camera images of a world frame, with per-pixel vehicle ids, depth and class.

It composes the ground (coperc.sim.render.ground), the boxes (coperc.sim.render.boxes) and
their shading (coperc.sim.render.shading, coperc.sim.render.looks), then applies the camera's
own effects (vignetting, rain on the lens, exposure, sensor noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from coperc.sim.camera import CameraRig
from coperc.sim.render.boxes import Hits, Prims, cast_boxes, scene_prims
from coperc.sim.render.ground import GroundClipmap, ground_rays
from coperc.sim.render.looks import HEADLIGHT_COLOUR, LOOKS, Look, haze_weight, low_beams
from coperc.sim.render.shading import ground_light, rain_streaks, shade_boxes, sky
from coperc.sim.world import WorldFrame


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


class Renderer:
    """Renders a CAV's camera rig: images and per-pixel vehicle ids.

    One renderer serves every CAV of a scenario; it caches ground windows (shared by CAVs whose
    surroundings they cover) and per-camera ray tables.
    """

    def __init__(self, rig: CameraRig, max_distance: float, seed: int):
        self.rig = rig
        self.max_distance = float(max_distance)
        self.seed = int(seed)
        self._rays = ground_rays(rig, self.max_distance)
        self._ground = GroundClipmap(self._rays, self.seed)
        self._backgrounds: dict[str, np.ndarray] = {}
        self._terms: dict[tuple[str, float], tuple] = {}
        rays = rig.pixel_rays()
        self._ray_length = np.linalg.norm(rays, axis=-1).reshape(-1).astype(np.float32)
        self._vignette = (0.65 + 0.35 / self._ray_length ** 3)[:, None]   # softened cos^3 fall-off
        rng = np.random.default_rng([self.seed, 0x5E75])
        self._noise = rng.standard_normal(self._ray_length.size * 3 + 4096).astype(np.float32)
        self._streaks = rain_streaks(rng, 8, rig.width, rig.height)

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
        ground = self._ground.sample(frame.road, pose)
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
        prims = scene_prims(frame, cav_id, self.max_distance)
        hits = cast_boxes(prims, cam_to_world, rig.K, rig.width, rig.height)
        distance = hits.depth * self._ray_length[hits.pixel]
        beams = look.beams * self._beams_at(hits, prims, pose)[:, None] if look.beams else None
        colour, glowing = shade_boxes(hits, prims, look, rain, beams)
        fade = haze_weight(distance, self.max_distance, rain)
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

    # --- ground light and sky -----------------------------------------------------------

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
            fade = haze_weight(rays.distance, self.max_distance, rain)[:, None]
            light = np.broadcast_to(ground_light(look, rain), (rays.index.size, 3))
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
            self._backgrounds[look_name] = sky(self._rays.elevation, LOOKS[look_name])
        return self._backgrounds[look_name]

    # --- helpers ---------------------------------------------------------------------------

    @staticmethod
    def _beams_at(hits: Hits, prims: Prims, pose: np.ndarray) -> np.ndarray:
        """(n,) own low-beam light at the box hits (from their position in the vehicle frame)."""
        yaw = prims.yaw[hits.prim]
        c, s = np.cos(yaw), np.sin(yaw)
        wx = prims.centre[hits.prim, 0] + c * hits.local[:, 0] - s * hits.local[:, 1] - pose[0, 3]
        wy = prims.centre[hits.prim, 1] + s * hits.local[:, 0] + c * hits.local[:, 1] - pose[1, 3]
        return low_beams(pose[0, 0] * wx + pose[1, 0] * wy, pose[0, 1] * wx + pose[1, 1] * wy)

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
