"""The traffic world: highway-env stepped in lockstep at the scenario's frame rate.

Every vehicle, the controlled ones included, is driven by highway-env's own traffic model
(IDM + MOBIL): highway-env's controlled vehicles are replaced on the road by IDM copies, so
connected vehicles (CAVs) drive like the rest of the traffic instead of crashing under a fixed
action. A run is longer than an episode: when highway-env ends one, the world resets the traffic
with the next seed and carries on; coperc's vehicle ids keep counting, so they stay unique.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from coperc.config import Scenario
from coperc.geometry import from_highway, pose_matrix
from coperc.sim.road import RoadGeometry, road_geometry

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # highway-env imports pygame

VEHICLE_HEIGHT_M = 1.5
OBSTACLE_HEIGHT_M = 1.0
CAR_COLOURS = (  # body colours of real traffic, RGB
    (200, 200, 205), (30, 30, 35), (150, 150, 155), (240, 240, 240), (20, 40, 110),
    (150, 20, 25), (60, 90, 60), (200, 160, 40), (90, 60, 40), (40, 110, 170),
)


@dataclass(frozen=True)
class Box:
    """An upright box on the ground: centre (x, y), yaw, and full sizes, world frame."""

    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float

    def pose(self) -> np.ndarray:
        """4x4 box-to-world transform (origin at the centre of the footprint, on the ground)."""
        return pose_matrix(self.x, self.y, self.yaw)

    def footprint(self) -> np.ndarray:
        """(4, 2) world corners: front-left, front-right, rear-right, rear-left."""
        hl, hw = self.length / 2.0, self.width / 2.0
        local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return local @ np.array([[c, s], [-s, c]]) + np.array([self.x, self.y])


@dataclass(frozen=True)
class VehicleState(Box):
    """A vehicle at one frame: its coperc id, box, speed (m/s) and body colour (RGB)."""

    vehicle_id: int = -1
    speed: float = 0.0
    colour: tuple[int, int, int] = (200, 200, 200)


@dataclass(frozen=True)
class Appearance:
    """Lighting ('day', 'dusk', 'night') and rain intensity (0 dry .. 1 heavy) of an episode."""

    lighting: str
    rain: float


@dataclass(frozen=True)
class WorldFrame:
    """Everything the world knows at one simulated instant."""

    index: int
    time: float
    episode: int
    vehicles: tuple[VehicleState, ...]
    cav_ids: tuple[int, ...]
    road: RoadGeometry
    occluders: tuple[Box, ...]
    appearance: Appearance

    def vehicle(self, vehicle_id: int) -> VehicleState:
        """The vehicle with this coperc id (KeyError if it is not on the road now)."""
        for v in self.vehicles:
            if v.vehicle_id == vehicle_id:
                return v
        raise KeyError(f"vehicle {vehicle_id} is not in frame {self.index}")

    @property
    def ego_id(self) -> int:
        """The ego is the first CAV."""
        return self.cav_ids[0]


class World:
    """Steps a scenario's highway-env traffic and reports `WorldFrame`s."""

    def __init__(self, scenario: Scenario):
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers the environments)

        self.scenario = scenario
        self._dt = 1.0 / scenario.frame_rate
        config = dict(scenario.env.config)
        config.update(
            simulation_frequency=scenario.frame_rate,  # one physics step per frame: a clean clock
            policy_frequency=scenario.frame_rate,
            duration=scenario.episode_seconds,
            action={"type": "MultiAgentAction",
                    "action_config": {"type": "DiscreteMetaAction", "lateral": False}},
            observation={"type": "Kinematics"},
        )
        with warnings.catch_warnings():  # "intersection-v1 is out of date": v1 is the one we want
            warnings.simplefilter("ignore", DeprecationWarning)
            self._env = gym.make(scenario.env.id, render_mode=None, config=config)
        self._rng = np.random.default_rng(scenario.seed)
        self._next_id = 0
        self._episode = -1
        self._index = -1
        self._cav_objects: list = []
        self._static_boxes = tuple(
            Box(o.x, o.y, np.radians(o.yaw_deg), o.length, o.width, o.height) for o in scenario.occluders)
        self._reset_traffic()

    # --- public ---------------------------------------------------------------------------

    @property
    def env(self):
        """The underlying highway-env environment (for inspection; the world steps it)."""
        return self._env.unwrapped

    @property
    def road(self) -> RoadGeometry:
        """Static road geometry of the current episode."""
        return self._road

    def step(self) -> WorldFrame:
        """Advance one frame (the first call returns frame 0, the state after reset)."""
        if self._index >= 0:
            env = self._env.unwrapped
            _, _, terminated, truncated, _ = self._env.step(tuple(1 for _ in env.controlled_vehicles))
            if terminated or truncated:
                self._reset_traffic()
            else:
                self._refresh_cavs()
        self._index += 1
        return self._snapshot()

    def frames(self, count: int) -> Iterator[WorldFrame]:
        """Yield the next `count` frames."""
        for _ in range(count):
            yield self.step()

    def close(self) -> None:
        """Release the highway-env environment."""
        self._env.close()

    # --- traffic --------------------------------------------------------------------------

    def _reset_traffic(self) -> None:
        from highway_env import utils

        self._episode += 1
        self._env.reset(seed=self.scenario.seed * 10007 + self._episode)
        env = self._env.unwrapped
        traffic_class = utils.class_from_path(env.config["other_vehicles_type"])
        road = env.road
        cavs = []
        for controlled in env.controlled_vehicles:
            idm = traffic_class.create_from(controlled)
            road.vehicles[road.vehicles.index(controlled)] = idm
            cavs.append(idm)
        for v in road.vehicles:
            self._tag(v)
        count = self.scenario.cavs.count
        if self.scenario.cavs.choose == "nearest":
            cavs = cavs[:1]
        self._cav_objects = cavs[:count]
        self._refresh_cavs()
        self._road = road_geometry(road)
        lighting = tuple(self.scenario.appearance.lighting)
        rain = self._rng.random() < self.scenario.appearance.rain_probability
        self._appearance = Appearance(
            lighting=str(lighting[self._rng.integers(len(lighting))]),
            rain=float(self._rng.uniform(0.4, 1.0)) if rain else 0.0)
        obstacles = tuple(
            self._box_of(o, OBSTACLE_HEIGHT_M) for o in road.objects)
        self._occluders = self._static_boxes + obstacles

    def _tag(self, vehicle) -> int:
        if not hasattr(vehicle, "coperc_id"):
            vehicle.coperc_id = self._next_id
            vehicle.coperc_colour = CAR_COLOURS[self._rng.integers(len(CAR_COLOURS))]
            self._next_id += 1
        return vehicle.coperc_id

    def _refresh_cavs(self) -> None:
        """Keep `cavs.count` CAVs: drop those that left the road, fill with the nearest others."""
        road = self._env.unwrapped.road
        for v in road.vehicles:
            self._tag(v)
        on_road = {id(v) for v in road.vehicles}
        self._cav_objects = [v for v in self._cav_objects if id(v) in on_road]
        missing = self.scenario.cavs.count - len(self._cav_objects)
        if missing <= 0 or not road.vehicles:
            return
        anchor = self._cav_objects[0].position if self._cav_objects else road.vehicles[0].position
        taken = {id(v) for v in self._cav_objects}
        others = sorted((v for v in road.vehicles if id(v) not in taken),
                        key=lambda v: float(np.linalg.norm(v.position - anchor)))
        self._cav_objects.extend(others[:missing])

    @staticmethod
    def _box_of(obj, height: float) -> Box:
        x, y, yaw = from_highway(obj.position[0], obj.position[1], obj.heading)
        return Box(x, y, yaw, float(obj.LENGTH), float(obj.WIDTH), height)

    def _snapshot(self) -> WorldFrame:
        road = self._env.unwrapped.road
        vehicles = []
        for v in road.vehicles:
            x, y, yaw = from_highway(v.position[0], v.position[1], v.heading)
            vehicles.append(VehicleState(
                x, y, yaw, float(v.LENGTH), float(v.WIDTH), VEHICLE_HEIGHT_M,
                vehicle_id=self._tag(v), speed=float(v.speed), colour=v.coperc_colour))
        return WorldFrame(
            index=self._index,
            time=self._index * self._dt,
            episode=self._episode,
            vehicles=tuple(vehicles),
            cav_ids=tuple(v.coperc_id for v in self._cav_objects),
            road=self._road,
            occluders=self._occluders,
            appearance=self._appearance,
        )
