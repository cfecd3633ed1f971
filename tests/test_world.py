"""The world: lockstep clock, frames from highway-env, runs longer than an episode."""

import dataclasses
from pathlib import Path

import numpy as np

from coperc.config import load_scenario
from coperc.sim.world import World

ROOT = Path(__file__).resolve().parents[1]


def _scenario(name="intersection", **changes):
    return dataclasses.replace(load_scenario(ROOT / "scenarios" / f"{name}.yaml"), **changes)


def test_frames_mirror_highway_env_state_in_coperc_frame():
    world = World(_scenario())
    for frame in world.frames(15):
        hw = {v.coperc_id: v for v in world.env.road.vehicles}
        assert {v.vehicle_id for v in frame.vehicles} == set(hw)
        for v in frame.vehicles:
            src = hw[v.vehicle_id]
            assert np.isclose(v.x, src.position[0]) and np.isclose(v.y, -src.position[1])
            assert np.isclose(np.cos(v.yaw), np.cos(src.heading)) and np.isclose(np.sin(v.yaw), -np.sin(src.heading))
    assert frame.index == 14 and np.isclose(frame.time, 1.4)
    world.close()


def test_run_continues_across_episodes_with_unique_ids():
    world = World(_scenario(episode_seconds=2.0))  # an episode is 20 frames at 10 Hz
    frames = list(world.frames(65))
    world.close()
    assert [f.index for f in frames] == list(range(65))
    assert np.allclose([f.time for f in frames], np.arange(65) / 10)
    episodes = [f.episode for f in frames]
    assert episodes[0] == 0 and episodes[-1] >= 2 and episodes == sorted(episodes)
    ids_by_episode = {}
    for f in frames:
        ids_by_episode.setdefault(f.episode, set()).update(v.vehicle_id for v in f.vehicles)
    all_ids = [i for ids in ids_by_episode.values() for i in ids]
    assert len(all_ids) == len(set(all_ids))  # an id never comes back in a later episode
    for f in frames:
        assert len(f.cav_ids) == 4 and len(set(f.cav_ids)) == 4
        assert set(f.cav_ids) <= {v.vehicle_id for v in f.vehicles}


def test_same_seed_same_traffic_other_seed_other_traffic():
    def positions(seed):
        world = World(_scenario(seed=seed))
        out = [(v.vehicle_id, round(v.x, 6), round(v.y, 6)) for f in world.frames(10) for v in f.vehicles]
        world.close()
        return out
    assert positions(5) == positions(5)
    assert positions(5) != positions(6)


def test_single_controlled_vehicle_scenario_picks_nearest_traffic():
    world = World(_scenario("roundabout"))
    frame = world.step()
    world.close()
    assert len(frame.cav_ids) == 3
    first = frame.vehicle(frame.cav_ids[0])
    rest = [v for v in frame.vehicles if v.vehicle_id not in frame.cav_ids]
    chosen = [np.hypot(frame.vehicle(c).x - first.x, frame.vehicle(c).y - first.y) for c in frame.cav_ids[1:]]
    others = [np.hypot(v.x - first.x, v.y - first.y) for v in rest]
    assert not others or max(chosen) <= min(others)
    assert len(frame.occluders) >= 1  # the scenario's monument


def test_occluders_and_appearance_come_from_the_scenario():
    scn = _scenario()
    world = World(scn)
    frame = world.step()
    world.close()
    assert len(frame.occluders) == len(scn.occluders)
    assert frame.occluders[0].x == scn.occluders[0].x
    assert frame.appearance.lighting in scn.appearance.lighting
    assert 0.0 <= frame.appearance.rain <= 1.0
