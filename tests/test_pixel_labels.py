"""Per-pixel depth and class labels of the rendered cameras (image-space supervision) agree with the scene."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from coperc.cli import main
from coperc.config import load_scenario
from coperc.data.writer import depth_png
from coperc.sim.render import BUILDING, LANE, OTHER, PIXEL_CLASSES, ROAD, VEHICLE
from coperc.sim.sensors import Sensors
from coperc.sim.world import World

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene():
    scenario = load_scenario(ROOT / "scenarios" / "intersection.yaml")
    world = World(scenario)
    try:
        frame = list(world.frames(30))[-1]
    finally:
        world.close()
    sensors = Sensors(scenario)
    return frame, sensors, sensors.observe(frame)


def _world_points(sensors: Sensors, obs, cam, row, col) -> np.ndarray:
    """Back-project pixels through their depth into the world frame (N, 3)."""
    rays = sensors.rig.pixel_rays()[cam, row, col] * obs.depth[cam, row, col, None]
    to_world = obs.pose @ sensors.rig.cam_to_vehicle[cam]
    return np.einsum("nij,nj->ni", to_world[:, :3, :3], rays) + to_world[:, :3, 3]


def test_a_vehicle_pixel_depth_back_projects_into_that_vehicles_footprint(scene):
    frame, sensors, observations = scene
    checked = 0
    for obs in observations.values():
        view_ids = sensors.renderer.render(frame, obs.vehicle_id).vehicle_ids
        cam, row, col = np.nonzero(obs.pixel_labels == VEHICLE)
        assert np.array_equal(view_ids[cam, row, col] >= 0, np.ones(len(cam), bool))
        points = _world_points(sensors, obs, cam, row, col)
        for vid in np.unique(view_ids[cam, row, col]):
            v = frame.vehicle(int(vid))
            mine = view_ids[cam, row, col] == vid
            local = (points[mine, :2] - (v.x, v.y)) @ np.array([[np.cos(v.yaw), -np.sin(v.yaw)],
                                                               [np.sin(v.yaw), np.cos(v.yaw)]])
            assert np.all(np.abs(local[:, 0]) <= v.length / 2 + 0.05), vid
            assert np.all(np.abs(local[:, 1]) <= v.width / 2 + 0.05), vid
            assert np.all((points[mine, 2] >= -0.05) & (points[mine, 2] <= v.height + 0.05)), vid
            checked += int(mine.sum())
    assert checked > 100     # the frame shows vehicles


def test_ground_labels_agree_with_the_bev_ground_truth(scene):
    frame, sensors, observations = scene
    for obs in observations.values():
        labels = obs.pixel_labels
        assert set(np.unique(labels)) <= set(range(len(PIXEL_CLASSES)))
        assert {ROAD, VEHICLE, BUILDING, OTHER} <= set(np.unique(labels).tolist())
        assert np.all(obs.depth[labels != OTHER] > 0)
        cam, row, col = np.nonzero((labels == ROAD) | (labels == LANE))
        points = _world_points(sensors, obs, cam, row, col)
        assert np.allclose(points[:, 2], 0.0, atol=1e-3)                       # on the ground
        vehicle_xy = (np.linalg.inv(obs.pose) @ np.c_[points, np.ones(len(points))].T).T[:, :2]
        cells = np.floor(obs.grid.to_pixels(vehicle_xy) + 0.5).astype(int)
        inside = (cells >= 0).all(1) & (cells[:, 0] < obs.grid.width) & (cells[:, 1] < obs.grid.height)
        drivable = obs.bev[1][cells[inside, 1], cells[inside, 0]]
        assert inside.sum() > 1000 and drivable.mean() > 0.95                   # anti-aliased edges aside
        lane = labels[cam[inside], row[inside], col[inside]] == LANE
        np.testing.assert_array_equal(lane, obs.bev[2][cells[inside, 1], cells[inside, 0]])


def test_depth_png_keeps_millimetres_and_marks_nothing_in_range():
    depth = np.array([[0.0, 1.2344, 80.0], [12.0005, 65.5, 65.535]], dtype=np.float32)
    png = depth_png(depth)
    assert png.dtype == np.uint16
    assert png.tolist() == [[0, 1234, 65535], [12000, 65500, 65535]]


def test_dataset_writes_the_aux_labels_on_request(tmp_path, scene):
    out = tmp_path / "data"
    assert main(["dataset", str(ROOT / "scenarios" / "highway.yaml"), "--frames", "2", "--out", str(out),
                 "--split", "train", "--aux-labels"]) == 0
    depth = sorted(out.rglob("*_depth0.png"))
    labels = sorted(out.rglob("*_labels3.png"))
    assert len(depth) == len(labels) == 2 * 4          # 2 frames x 4 CAVs
    label = cv2.imread(str(labels[0]), cv2.IMREAD_UNCHANGED)
    assert label.dtype == np.uint8 and label.shape == (96, 128) and label.max() < len(PIXEL_CLASSES)
    assert cv2.imread(str(depth[0]), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    assert main(["dataset", str(ROOT / "scenarios" / "highway.yaml"), "--frames", "1", "--out", str(tmp_path / "plain"),
                 "--split", "train"]) == 0
    assert not list((tmp_path / "plain").rglob("*_depth*.png"))


def test_image_losses_train_on_aux_labelled_data(tmp_path):
    """A dataset written with --aux-labels loads with depth and classes, and a TVB with image-space
    supervision fits them (both image terms fall) while the plain recipe ignores them."""
    import dataclasses

    import torch

    from coperc.data.memory import SplitInMemory
    from coperc.models.checkpoint import build_model
    from coperc.models.config import PRESETS

    out = tmp_path / "data"
    assert main(["dataset", str(ROOT / "scenarios" / "highway.yaml"), "--frames", "1", "--out", str(out),
                 "--split", "train", "--aux-labels"]) == 0
    split = SplitInMemory.load(out, "train")
    batch = split.batch(torch.arange(2))
    assert batch["depth"].shape == batch["images"].shape[:2] + batch["images"].shape[-2:]
    assert batch["pixel_labels"].dtype == torch.long and int(batch["pixel_labels"].max()) < len(PIXEL_CLASSES)
    assert float(batch["depth"].max()) > 5.0
    torch.manual_seed(0)
    small = dict(backbone_widths=(8, 8, 16, 16), embed_dim=16, heads=2, latent_channels=(8, 8, 8),
                 decoder_channels=(8, 8), head_channels=8, baf_hidden=8, samples=2, train_samples=2)
    plain = build_model("tvb", dataclasses.replace(PRESETS["tvb"], **small)).train()
    assert "image_depth" not in plain(batch)["losses"]
    model = build_model("tvb", dataclasses.replace(PRESETS["tvb"], image_depth_weight=1.0, image_class_weight=1.0,
                                                   **small)).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=5e-3)
    history = []
    for step in range(30):
        losses = model(batch, step=step)["losses"]
        optimiser.zero_grad()
        losses["total"].backward()
        optimiser.step()
        history.append((losses["image_depth"].item(), losses["image_class"].item()))
    first, last = np.array(history[:3]).mean(0), np.array(history[-3:]).mean(0)
    assert np.all(last < 0.8 * first), history
