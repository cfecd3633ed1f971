"""BEV ground truth: grid convention, exact vehicle footprints, road layers."""

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from coperc.config import load_scenario
from coperc.geometry import BevGrid, flip_y, invert, pose_matrix, transform_points
from coperc.sim.bev import fill_convex_by_centres, rasterise_boxes, rasterise_road
from coperc.sim.world import Box, World

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def test_grid_cell_centres_follow_design_convention():
    grid = BevGrid(4, 6, 0.5)
    centres = grid.cell_centres()
    assert centres[0, 0].tolist() == [0.75, 1.25]      # top-left: ahead and to the left
    assert centres[3, 5].tolist() == [-0.75, -1.25]    # bottom-right: behind and to the right
    px = grid.to_pixels(centres.reshape(-1, 2))
    cols, rows = np.meshgrid(np.arange(6), np.arange(4))
    assert np.allclose(px, np.stack([cols.ravel(), rows.ravel()], axis=1))
    assert np.allclose(grid.from_pixels(px), centres.reshape(-1, 2))


def test_box_ahead_and_left_lands_top_left():
    grid = BevGrid(40, 40, 0.5)
    mask = rasterise_boxes([Box(6.0, 4.0, 0.0, 2.0, 2.0, 1.5)], np.eye(4), grid)
    rows, cols = np.nonzero(mask)
    assert rows.mean() < 20 and cols.mean() < 20
    assert mask.sum() == 16  # 2 m x 2 m at 0.5 m cells, aligned with the grid


def test_fill_convex_matches_point_in_polygon_for_rotated_boxes():
    rng = np.random.default_rng(0)
    for _ in range(50):
        centre = rng.uniform(5, 35, size=2)
        angle = rng.uniform(-np.pi, np.pi)
        size = rng.uniform(1, 8, size=2)
        c, s = np.cos(angle), np.sin(angle)
        corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * size / 2 @ np.array([[c, s], [-s, c]]) + centre
        mask = np.zeros((40, 40), dtype=bool)
        fill_convex_by_centres(mask, corners[::-1] if rng.random() < 0.5 else corners)
        cols, rows = np.meshgrid(np.arange(40), np.arange(40))
        ref = MplPath(corners).contains_points(np.stack([cols.ravel(), rows.ravel()], 1)).reshape(40, 40)
        assert (mask != ref).sum() <= 1  # only a centre exactly on an edge may differ


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.fixture(scope="module")
def world_frames():
    world = World(load_scenario(ROOT / "scenarios" / "intersection.yaml"))
    frames = []
    for frame in world.frames(40):
        if frame.index % 10 == 9:
            frames.append((frame, {v.coperc_id: v.polygon() for v in world.env.road.vehicles}))
    world.close()
    return frames


def test_vehicle_raster_matches_highway_env_polygon(world_frames):
    """Every vehicle near every CAV, rasterised by coperc, against highway-env's own polygon."""
    scn = load_scenario(ROOT / "scenarios" / "intersection.yaml")
    grid = BevGrid(scn.bev.cells, scn.bev.cells, scn.bev.resolution)
    centres = grid.cell_centres().reshape(-1, 2)
    checked = 0
    for frame, polygons in world_frames:
        for cav in frame.cav_ids:
            pose = frame.vehicle(cav).pose()
            for v in frame.vehicles:
                if v.vehicle_id == cav:
                    continue
                local = transform_points(invert(pose), flip_y(polygons[v.vehicle_id][:4]))
                ref = MplPath(local).contains_points(centres).reshape(grid.height, grid.width)
                if ref.sum() < 20:  # off the grid or only clipped by its edge
                    continue
                ours = rasterise_boxes([v], pose, grid)
                assert _iou(ours, ref) > 0.95, (frame.index, cav, v.vehicle_id)
                checked += 1
    assert checked >= 10


def test_road_layers_are_plausible(world_frames):
    frame, _ = world_frames[0]
    grid = BevGrid(128, 128, 0.5)
    pose = frame.vehicle(frame.cav_ids[0]).pose()
    drivable, lane = rasterise_road(frame.road, pose, grid)
    assert drivable[64, 64]  # the CAV stands on the road
    assert 0.05 < drivable.mean() < 0.6
    assert 0.002 < lane.mean() < 0.1
    # Away from the road: a CAV lifted far off the map sees no road at all.
    empty, no_lane = rasterise_road(frame.road, pose_matrix(1e4, 1e4, 0.0), grid)
    assert not empty.any() and not no_lane.any()
