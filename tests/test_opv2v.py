"""OPV2V camera-track layout: writer/loader round trip, real-data conventions, groups, bad files."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from torch.utils.data import DataLoader

from coperc.config import Scenario
from coperc.data.carla import lidar_to_camera_carla
from coperc.data.annotation import vehicles_in_ego_frame
from coperc.data.errors import DatasetError, DatasetWarning
from coperc.data.opv2v import Opv2vDataset, Opv2vGroupDataset
from coperc.data.writer import write_frame, write_protocol
from coperc.geometry import BevGrid, invert, rotation_xyz, wrap_angle, yaw_of
from coperc.sim.road import RoadGeometry
from coperc.sim.sensors import CavObservation
from coperc.sim.world import Appearance, VehicleState, WorldFrame

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "opv2v"
SPLIT, SCENARIO, FRAME = "train", "synthetic_seed3", 5
GRID = BevGrid(16, 20, 0.5)  # not square, so a swapped H/W cannot pass
IMAGE_H, IMAGE_W = 24, 32
K = np.array([[20.0, 0.0, 16.0], [0.0, 21.0, 12.0], [0.0, 0.0, 1.0]])
# (x, y, z, yaw deg counter-clockwise, pitch deg positive = looking down), as coperc mounts.
MOUNTS = ((1.2, 0.1, 1.6, 30.0, 10.0), (-1.0, 0.0, 1.7, 180.0, 5.0))


def cam_to_vehicle(x: float, y: float, z: float, yaw_deg: float, pitch_down_deg: float) -> np.ndarray:
    """OpenCV camera-to-vehicle, built independently of the code under test."""
    # Columns: camera x (right), y (down), z (forward) of a camera looking straight ahead.
    axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    out = np.eye(4)
    # rotation_xyz's positive pitch turns +x towards -z: looking down.
    out[:3, :3] = rotation_xyz(0.0, np.radians(pitch_down_deg), np.radians(yaw_deg)) @ axes
    out[:3, 3] = (x, y, z)
    return out


def vehicle(vid: int, x: float, y: float, yaw: float, speed: float = 5.0) -> VehicleState:
    return VehicleState(x, y, yaw, 4.8, 1.9, 1.5, vehicle_id=vid, speed=speed)


def make_frame() -> WorldFrame:
    vehicles = (
        vehicle(7, 12.3, -45.6, 0.7, speed=8.0),
        vehicle(9, 30.0, -20.0, -2.0),           # a CAV 31 m away
        vehicle(3, 15.0, -40.0, 2.5, speed=3.0),  # ordinary traffic next to the ego
        vehicle(11, 200.0, 100.0, 0.0),          # far away: not in anyone's annotation
        vehicle(12, 112.3, -45.6, 3.0),          # a CAV 100 m from CAV 7: out of comm range
    )
    return WorldFrame(index=FRAME, time=0.5, episode=0, vehicles=vehicles, cav_ids=(7, 9, 12),
                      road=RoadGeometry(drivable=(), lane_lines=()), occluders=(),
                      appearance=Appearance("day", 0.0))


def make_observation(frame: WorldFrame, vid: int, rng: np.random.Generator) -> CavObservation:
    me = frame.vehicle(vid)
    cams = len(MOUNTS)
    return CavObservation(
        vehicle_id=vid, frame=frame.index, time=frame.time, speed=me.speed, pose=me.pose(),
        images=rng.integers(0, 256, (cams, IMAGE_H, IMAGE_W, 3), dtype=np.uint8),
        intrinsics=np.repeat(K[None], cams, axis=0),
        cam_to_vehicle=np.stack([cam_to_vehicle(*m) for m in MOUNTS]),
        camera_names=("front", "back"), grid=GRID,
        bev=rng.random((3, GRID.height, GRID.width)) < 0.3,
        visibility=rng.random((GRID.height, GRID.width)) < 0.2,
        visibility_corp=rng.random((GRID.height, GRID.width)) < 0.4,
        seen_ids=frozenset(),
        depth=rng.random((cams, IMAGE_H, IMAGE_W)).astype(np.float32) * 80.0,
        pixel_labels=rng.integers(0, 5, (cams, IMAGE_H, IMAGE_W), dtype=np.uint8))


@pytest.fixture
def written(tmp_path):
    """A one-frame coperc dataset with CAVs 7, 9 and 12; returns (root, frame, observations)."""
    rng = np.random.default_rng(1)
    frame = make_frame()
    observations = {vid: make_observation(frame, vid, rng) for vid in frame.cav_ids}
    write_frame(tmp_path, SPLIT, SCENARIO, frame, observations, comm_range_m=70.0)
    return tmp_path, frame, observations


def cav_folder(root: Path, vid: int) -> Path:
    return root / SPLIT / SCENARIO / f"{vid:06d}"  # coperc zero-pads CAV folders to 6 digits


# --- writer + loader round trip -----------------------------------------------------------------

def test_export_then_load_returns_the_same_data(written):
    root, _, observations = written
    ds = Opv2vDataset(root, SPLIT)
    assert [(k.cav_id, k.timestamp) for k in ds.keys] == [(7, "000005"), (9, "000005"), (12, "000005")]
    for index, vid in enumerate((7, 9, 12)):
        obs, sample = observations[vid], ds[index]
        assert sample["images"].dtype == torch.float32
        assert sample["images"].shape == (2, 3, IMAGE_H, IMAGE_W)
        images = (sample["images"].permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()
        assert np.array_equal(images, obs.images)
        assert np.allclose(sample["intrinsics"].numpy(), obs.intrinsics, atol=1e-5)
        assert np.allclose(sample["cam_to_ego"].numpy(), obs.cam_to_vehicle, atol=1e-5)
        assert sample["pose"].dtype == torch.float64
        assert np.allclose(sample["pose"].numpy(), obs.pose, atol=1e-9)
        assert sample["bev"].shape == (3, GRID.height, GRID.width)
        assert np.array_equal(sample["bev"].numpy() == 1, obs.bev)
        assert np.array_equal(sample["visibility"].numpy() == 1, obs.visibility)
        assert np.array_equal(sample["visibility_corp"].numpy() == 1, obs.visibility_corp)
        assert (sample["scenario"], sample["cav_id"], sample["timestamp"]) == (SCENARIO, vid, FRAME)


def test_files_use_opv2v_conventions(written):
    root, frame, observations = written
    folder = cav_folder(root, 7)
    doc = yaml.safe_load((folder / "000005.yaml").read_text())
    ego_yaw_deg = np.degrees(0.7)
    # CARLA: y mirrored, yaw negated, degrees, km/h.
    assert np.allclose(doc["true_ego_pos"], [12.3, 45.6, 0.0, 0.0, -ego_yaw_deg, 0.0], atol=1e-9)
    assert doc["predicted_ego_pos"] == doc["true_ego_pos"]
    assert doc["ego_speed"] == pytest.approx(8.0 * 3.6)
    assert np.allclose(doc["lidar_pose"], [12.3, 45.6, 1.9, 0.0, -ego_yaw_deg, 0.0], atol=1e-9)
    # A camera looking 10 degrees down and 30 degrees to the left: CARLA pitch -10 (nose up is
    # positive), yaw -(ego yaw + 30).
    cords = doc["camera0"]["cords"]
    assert cords[3] == pytest.approx(0.0, abs=1e-9)
    assert cords[4] == pytest.approx(-(ego_yaw_deg + 30.0))
    assert cords[5] == pytest.approx(-10.0)
    assert cords[2] == pytest.approx(1.6)
    assert np.allclose(doc["camera0"]["intrinsic"], K)
    # extrinsic: the LiDAR origin seen from the camera, in UE4 camera axes (x fwd, y right, z up).
    lidar_cv = invert(observations[7].cam_to_vehicle[0]) @ np.array([0.0, 0.0, 1.9, 1.0])
    lidar_ue4 = [lidar_cv[2], lidar_cv[0], -lidar_cv[1]]
    assert np.allclose(np.array(doc["camera0"]["extrinsic"])[:3, 3], lidar_ue4, atol=1e-9)
    # Vehicles: those within comm range of CAV 7, itself excluded.
    assert set(doc["vehicles"]) == {9, 3}
    v3 = doc["vehicles"][3]
    assert np.allclose(v3["location"], [15.0, 40.0, 0.0])
    assert np.allclose(v3["center"], [0.0, 0.0, 0.75])
    assert np.allclose(v3["extent"], [2.4, 0.95, 0.75])
    assert v3["angle"][1] == pytest.approx(float(np.degrees(wrap_angle(-2.5))))
    assert v3["speed"] == pytest.approx(3.0 * 3.6)
    assert doc["bev_grid"] == {"cells": [16, 20], "resolution": 0.5}
    # Images are stored as real RGB PNGs (cv2 reads BGR), labels white on black.
    on_disk = cv2.imread(str(folder / "000005_camera1.png"))[..., ::-1]
    assert np.array_equal(on_disk, observations[7].images[1])
    lane = cv2.imread(str(folder / "000005_bev_lane.png"), cv2.IMREAD_UNCHANGED)
    assert lane.shape == (16, 20) and set(np.unique(lane)) <= {0, 255}
    assert np.array_equal(lane == 255, observations[7].bev[2])


def test_annotation_vehicles_in_ego_frame(written):
    root, frame, _ = written
    ann = Opv2vDataset(root, SPLIT).annotation(0)
    found = vehicles_in_ego_frame(ann)
    assert ann.vehicles[3].pose[2, 3] == pytest.approx(0.75)  # box centre = location + center
    assert np.allclose(ann.vehicles[3].extent, [2.4, 0.95, 0.75])
    world_to_ego = invert(frame.vehicle(7).pose())
    for vid in (3, 9):
        rel = world_to_ego @ frame.vehicle(vid).pose()
        x, y, yaw = found[vid]
        assert (x, y) == pytest.approx((rel[0, 3], rel[1, 3]), abs=1e-9)
        assert wrap_angle(yaw - yaw_of(rel)) == pytest.approx(0.0, abs=1e-9)


def test_image_size_resizes_and_rescales_intrinsics(written):
    root, _, _ = written
    sample = Opv2vDataset(root, SPLIT, image_size=(12, 16))[0]
    assert sample["images"].shape == (2, 3, 12, 16)
    assert np.allclose(sample["intrinsics"][0].numpy(), [[10.0, 0, 8.0], [0, 10.5, 6.0], [0, 0, 1]])


def test_protocol_describes_the_data(tmp_path):
    path = write_protocol(tmp_path, SPLIT, SCENARIO, Scenario(name="demo", seed=3, frame_rate=10))
    doc = yaml.safe_load(path.read_text())
    assert path == tmp_path / SPLIT / SCENARIO / "data_protocol.yaml"
    assert (doc["seed"], doc["frame_rate_hz"], doc["source_scenario"]) == (3, 10, "demo")
    assert [c["file"] for c in doc["cameras"]] == ["camera0", "camera1", "camera2", "camera3"]
    assert doc["bev_grid"] == {"cells": [128, 128], "resolution": 0.5}


def test_single_samples_batch_with_dataloader(written):
    root, _, _ = written
    batch = next(iter(DataLoader(Opv2vDataset(root, SPLIT), batch_size=3)))
    assert batch["images"].shape == (3, 2, 3, IMAGE_H, IMAGE_W)
    assert batch["cav_id"].tolist() == [7, 9, 12]
    assert batch["scenario"] == [SCENARIO] * 3


# --- the real OPV2V annotation ------------------------------------------------------------------

def real_layout(tmp_path: Path) -> Path:
    """The fixture yaml in OPV2V's layout, with dummy PNGs for the files the fixture lacks."""
    folder = tmp_path / "test" / "2021_08_24_21_29_28" / "4805"
    folder.mkdir(parents=True)
    shutil.copy(FIXTURE / "000069.yaml", folder / "000069.yaml")
    cv2.imwrite(str(folder / "000069_camera0.png"), np.full((600, 800, 3), 90, np.uint8))
    blank = np.zeros((256, 256), np.uint8)
    for name in ("bev_static", "bev_lane", "bev_visibility", "bev_visibility_corp"):
        cv2.imwrite(str(folder / f"000069_{name}.png"), blank)
    dynamic = np.zeros((256, 256, 3), np.uint8)
    dynamic[10, 20] = (0, 0, 1)  # any channel, any value > 0 counts
    cv2.imwrite(str(folder / "000069_bev_dynamic.png"), dynamic)
    return tmp_path


def test_real_opv2v_annotation_loads_to_expected_positions(tmp_path):
    ds = Opv2vDataset(real_layout(tmp_path), "test")
    sample, ann = ds[0], ds.annotation(0)
    assert (sample["scenario"], sample["cav_id"], sample["timestamp"]) == ("2021_08_24_21_29_28", 4805, 69)
    assert sample["images"].shape == (1, 3, 600, 800)
    # No bev_grid key: OPV2V's 256 x 256 grid.
    assert sample["bev"].shape == (3, 256, 256)
    assert sample["bev"][0].sum() == 1 and sample["bev"][0, 10, 20] == 1
    # The README's figures use yaw only; roll and pitch (~0.2 deg) move points by a few mm.
    x, y, _ = vehicles_in_ego_frame(ann)[4796]
    assert (x, y) == pytest.approx((-14.326, 4.617), abs=0.01)
    cam = sample["cam_to_ego"][0].double().numpy()
    # Samples of real OPV2V are in the frame its maps are a BevGrid in: the vehicle frame moved
    # half a cell (0.390625 / 2 m) forward and left, so the camera is that much further back and right.
    half = 0.390625 / 2
    assert cam[:3, 3] == pytest.approx((2.492 - half, -0.005 - half, 1.0), abs=0.01)
    assert np.allclose(sample["pose"].numpy(), ann.pose @ ann.bev_to_vehicle)
    # camera0 faces forward: OpenCV z forward, x to the vehicle's right, y down.
    assert np.allclose(cam[:3, 2], [1, 0, 0], atol=0.01)
    assert np.allclose(cam[:3, 0], [0, -1, 0], atol=0.01)
    assert np.allclose(cam[:3, 1], [0, 0, -1], atol=0.01)
    assert ann.lidar_to_vehicle[:2, 3] == pytest.approx((-0.502, 0.001), abs=0.01)
    assert ann.speed == pytest.approx(18.13 / 3.6)
    assert sample["intrinsics"][0, 0, 0] == pytest.approx(335.639852470912)
    # The writer's `extrinsic` reproduces what real OPV2V stores (lidar_pose is rounded to cm).
    doc = yaml.safe_load((FIXTURE / "000069.yaml").read_text())
    ours = lidar_to_camera_carla(doc["camera0"]["cords"], doc["lidar_pose"])
    stored = np.array(doc["camera0"]["extrinsic"])
    assert np.allclose(ours[:3, :3], stored[:3, :3], atol=1e-3)
    assert np.allclose(ours[:3, 3], stored[:3, 3], atol=0.02)


# --- groups ---------------------------------------------------------------------------------------

def test_group_puts_ego_first_and_excludes_out_of_range(written):
    root, frame, observations = written
    ds = Opv2vDataset(root, SPLIT)
    groups = Opv2vGroupDataset(ds)  # egos="first": CAV 7
    assert len(groups) == 1
    g = groups[0]
    assert g["cav_id"].tolist() == [7, 9, -1, -1, -1]
    assert g["present"].tolist() == [True, True, False, False, False]
    assert g["images"].shape == (5, 2, 3, IMAGE_H, IMAGE_W)
    assert torch.equal(g["images"][1], ds[1]["images"])
    assert torch.equal(g["bev"][0], ds[0]["bev"])
    expected = invert(frame.vehicle(7).pose()) @ frame.vehicle(9).pose()
    assert np.allclose(g["agent_to_ego"][1].numpy(), expected, atol=1e-5)
    assert np.allclose(g["agent_to_ego"][0].numpy(), np.eye(4), atol=1e-6)
    # Padding: empty images and labels, identity transforms.
    assert g["images"][2:].abs().sum() == 0 and g["bev"][2:].abs().sum() == 0
    assert torch.equal(g["agent_to_ego"][2:], torch.eye(4).expand(3, 4, 4))
    assert torch.equal(g["cam_to_ego"][2:], torch.eye(4).expand(3, 2, 4, 4))


def test_group_every_ego_nearest_peers_first_and_batching(written):
    root, _, _ = written
    groups = Opv2vGroupDataset(Opv2vDataset(root, SPLIT), egos="all")
    assert [g["cav_id"][0].item() for g in groups] == [7, 9, 12]
    assert groups[2]["present"].tolist() == [True, False, False, False, False]  # 12 is alone
    wide = Opv2vDataset(root, SPLIT, comm_range_m=200.0, max_agents=2)
    assert wide.group(wide.keys[0])["cav_id"].tolist() == [7, 9]  # 9 (31 m) before 12 (100 m)
    batch = next(iter(DataLoader(groups, batch_size=2)))
    assert batch["images"].shape == (2, 5, 2, 3, IMAGE_H, IMAGE_W)
    assert batch["present"].shape == (2, 5)


def test_recent_samples_are_read_once_and_give_the_same_groups(written, monkeypatch):
    root, _, _ = written
    plain, kept = Opv2vDataset(root, SPLIT, comm_range_m=200.0), Opv2vDataset(root, SPLIT, comm_range_m=200.0,
                                                                              recent_samples=4)
    reads = []
    read = Opv2vDataset._read
    monkeypatch.setattr(Opv2vDataset, "_read", lambda self, key, ann: reads.append(key) or read(self, key, ann))
    for a, b in zip(Opv2vGroupDataset(plain, egos="all"), Opv2vGroupDataset(kept, egos="all")):
        assert all(torch.equal(a[k], b[k]) for k in ("images", "bev", "agent_to_ego", "present", "cav_id"))
    reads.clear()
    list(Opv2vGroupDataset(kept, egos="all"))
    assert reads == []   # every sample of the three groups is still among the 4 kept
    list(Opv2vGroupDataset(plain, egos="all"))
    assert len(reads) == 9 and len(set(reads)) == 3   # each of 3 samples read in each of 3 groups


# --- bad files ------------------------------------------------------------------------------------

def _missing_camera(folder: Path) -> Path:
    path = folder / "000005_camera1.png"
    path.unlink()
    return path


def _truncated_camera(folder: Path) -> Path:
    path = folder / "000005_camera0.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def _garbage_label(folder: Path) -> Path:
    path = folder / "000005_bev_static.png"
    path.write_bytes(b"this is not a png" * 10)
    return path


def _wrong_size_label(folder: Path) -> Path:
    path = folder / "000005_bev_visibility.png"
    cv2.imwrite(str(path), np.zeros((20, 16), np.uint8))  # H and W swapped
    return path


def _malformed_yaml(folder: Path) -> Path:
    path = folder / "000005.yaml"
    path.write_text("camera0: {cords: [1, 2\nvehicles: ]")
    return path


def _missing_key(folder: Path) -> Path:
    path = folder / "000005.yaml"
    doc = yaml.safe_load(path.read_text())
    del doc["true_ego_pos"]
    path.write_text(yaml.safe_dump(doc))
    return path


def _bad_weather(folder: Path) -> Path:
    path = folder / "000005.yaml"
    doc = yaml.safe_load(path.read_text())
    doc["appearance"] = {"lighting": "day", "rain": "heavy"}
    path.write_text(yaml.safe_dump(doc))
    return path


BREAKERS = [_missing_camera, _truncated_camera, _garbage_label, _wrong_size_label,
            _malformed_yaml, _missing_key, _bad_weather]


@pytest.mark.parametrize("breaker", BREAKERS, ids=lambda f: f.__name__.strip("_"))
def test_bad_file_raises_dataset_error_naming_it(written, breaker):
    root, _, _ = written
    path = breaker(cav_folder(root, 9))
    ds = Opv2vDataset(root, SPLIT)
    assert ds[0]["cav_id"] == 7  # indexing does not read files; good samples still load
    with pytest.raises(DatasetError, match=re.escape(str(path))) as info:
        ds[1]
    assert info.value.path == path
    with pytest.raises(DatasetError, match=re.escape(str(path))):
        Opv2vGroupDataset(ds)[0]  # a bad peer fails the group in "fail" mode


@pytest.mark.parametrize("breaker", [_truncated_camera, _missing_key], ids=["png", "yaml"])
def test_skip_mode_skips_and_counts(written, breaker):
    root, _, _ = written
    path = breaker(cav_folder(root, 9))
    ds = Opv2vDataset(root, SPLIT, on_error="skip")
    with pytest.warns(DatasetWarning, match=re.escape(str(path))):
        sample = ds[1]
    assert sample["cav_id"] == 12  # the next good sample stands in
    assert list(ds.skipped) == [str(path)]
    assert [ds[i]["cav_id"] for i in range(len(ds))] == [7, 12, 12]
    assert len(ds.skipped) == 1  # counted once, however often it is met
    group = Opv2vGroupDataset(ds)[0]  # the bad peer is left out of CAV 7's group
    assert group["cav_id"].tolist() == [7, -1, -1, -1, -1]


def test_missing_or_empty_split_folder(tmp_path):
    with pytest.raises(DatasetError, match=re.escape(str(tmp_path / "train"))):
        Opv2vDataset(tmp_path, "train")
    (tmp_path / "train" / "scenario" / "1").mkdir(parents=True)
    with pytest.raises(DatasetError, match="no samples"):
        Opv2vDataset(tmp_path, "train")
