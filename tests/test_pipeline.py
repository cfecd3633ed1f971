"""End to end: `coperc dataset` writes what the simulator sensed; `coperc show` draws it."""

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from coperc.cli import main
from coperc.config import load_scenario
from coperc.data.opv2v import Opv2vDataset, Opv2vGroupDataset
from coperc.sim.sensors import Sensors
from coperc.sim.world import World

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "intersection.yaml"


def test_dataset_command_round_trips_what_the_simulator_sensed(tmp_path):
    assert main(["dataset", str(SCENARIO), "--frames", "2", "--stride", "3", "--out", str(tmp_path),
                 "--split", "test", "--seed", "7"]) == 0
    folder = tmp_path / "test" / "intersection_seed7"
    assert (folder / "data_protocol.yaml").is_file()
    data = Opv2vDataset(tmp_path, "test")
    assert len(data) == 2 * 4

    scn = dataclasses.replace(load_scenario(SCENARIO), seed=7)
    world, sensors = World(scn), Sensors(scn)
    frames = list(world.frames(4))
    world.close()
    expected = sensors.observe(frames[3])  # stride 3 keeps frames 0 and 3
    for cav, obs in expected.items():
        sample = data.load(next(k for k in data.keys if k.cav_id == cav and int(k.timestamp) == 3))
        images = (sample["images"].permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
        assert np.array_equal(images, obs.images)
        assert np.allclose(sample["pose"].numpy(), obs.pose, atol=1e-4)
        assert np.allclose(sample["cam_to_ego"].numpy(), obs.cam_to_vehicle, atol=1e-4)
        assert np.allclose(sample["intrinsics"].numpy(), obs.intrinsics, atol=1e-4)
        assert torch.equal(sample["bev"].bool(), torch.from_numpy(obs.bev))
        assert torch.equal(sample["visibility"].bool(), torch.from_numpy(obs.visibility))
    group = Opv2vGroupDataset(data)[0]
    assert group["present"].sum() >= 2 and group["images"].shape[:2] == (5, 4)


def test_show_command_writes_a_picture(tmp_path):
    out = tmp_path / "show.png"
    assert main(["show", str(SCENARIO), "--frame", "3", "--out", str(out)]) == 0
    picture = cv2.imread(str(out))
    assert picture is not None and picture.shape[0] >= 4 * 96 and picture.shape[1] > picture.shape[0]


def test_dataset_writes_episodes_of_consecutive_seeds_with_their_weather(tmp_path):
    assert main(["dataset", str(SCENARIO), "--frames", "1", "--episodes", "2", "--seed", "7",
                 "--rain-probability", "1", "--out", str(tmp_path)]) == 0
    for seed in (7, 8):
        docs = [yaml.safe_load(p.read_text()) for p in (tmp_path / "train" / f"intersection_seed{seed}").glob("*/*.yaml")
                if p.name != "data_protocol.yaml"]
        assert len(docs) == 4
        world = World(dataclasses.replace(load_scenario(SCENARIO), seed=seed,
                                          appearance=dataclasses.replace(load_scenario(SCENARIO).appearance,
                                                                         rain_probability=1.0)))
        frame = world.step()
        world.close()
        assert frame.appearance.rain >= 0.4
        assert all(doc["appearance"] == {"lighting": frame.appearance.lighting, "rain": frame.appearance.rain}
                   for doc in docs)
    assert sorted(p.name for p in (tmp_path / "train").iterdir()) == ["intersection_seed7", "intersection_seed8"]


def test_dataset_refuses_a_rain_probability_outside_0_to_1(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["dataset", str(SCENARIO), "--rain-probability", "1.5", "--out", str(tmp_path)])
    assert "--rain-probability: expected a number from 0 to 1, got 1.5" in capsys.readouterr().err
