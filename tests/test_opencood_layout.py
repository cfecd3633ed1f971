"""Datasets OpenCOOD/CoBEVT read as they are, and real OPV2V maps placed where OPV2V drew them.

`opencood_index` does what OpenCOOD's base dataset and CoBEVT's camera loaders do (written here from
their documented behaviour, not copied): scenario folders and CAV folders are sorted as strings,
a negative id (a roadside unit) is moved last, the first CAV is the ego, and every CAV is looked up
at each of the ego's timestamps, with its `<ts>.yaml`, `<ts>_camera<i>.png` and BEV pngs.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from coperc.cli import main
from coperc.data.carla import opv2v_bev_to_vehicle
from coperc.data.layout import BEV_FILES, VISIBILITY_FILES, cav_folder_name
from coperc.data.opv2v import Opv2vDataset
from coperc.geometry import BevGrid

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "opv2v"
FRAMES, CAMERAS = 40, 4

# Two CAVs in light highway traffic whose episodes last 2 s at 10 Hz: 40 frames hold a reset,
# after which every vehicle, so every CAV, has a new id.
TINY = """\
name: tiny
seed: 4
frame_rate: 10
episode_seconds: 2
env:
  id: highway-v0
  config: {controlled_vehicles: 1, vehicles_count: 4, lanes_count: 2}
cavs: {count: 2, choose: nearest}
cameras: {width: 32, height: 24}
bev: {cells: 16, resolution: 2.0}
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """The split folder of a 40-frame `coperc dataset` of the tiny scenario."""
    root = tmp_path_factory.mktemp("opencood")
    scenario = root / "tiny.yaml"
    scenario.write_text(TINY)
    assert main(["dataset", str(scenario), "--frames", str(FRAMES), "--out", str(root / "ds"),
                 "--split", "train"]) == 0
    return root / "ds" / "train"


def opencood_index(split_dir: Path) -> dict[str, dict[str, dict[str, dict[str, str]]]]:
    """scenario -> CAV folder -> timestamp -> file kind -> path, built as OpenCOOD builds it."""
    database = {}
    for scenario in sorted(x for x in os.listdir(split_dir) if (split_dir / x).is_dir()):
        folder = split_dir / scenario
        cav_list = sorted(x for x in os.listdir(folder) if (folder / x).is_dir())
        assert cav_list, f"{folder}: no CAV folder"
        if int(cav_list[0]) < 0:  # roadside units are never the ego
            cav_list = cav_list[1:] + [cav_list[0]]
        database[scenario] = {}
        for cav in cav_list:
            cav_path = folder / cav
            yaml_files = sorted(x for x in os.listdir(cav_path) if x.endswith(".yaml") and "additional" not in x)
            database[scenario][cav] = {}
            for timestamp in (x.replace(".yaml", "") for x in yaml_files):
                files = {"yaml": str(cav_path / f"{timestamp}.yaml")}
                files.update({f"camera{i}": str(cav_path / f"{timestamp}_camera{i}.png") for i in range(CAMERAS)})
                files.update({name: str(cav_path / f"{timestamp}_{name}.png")
                              for name in BEV_FILES + VISIBILITY_FILES})
                database[scenario][cav][timestamp] = files
    return database


def opencood_samples(database: dict) -> list[tuple[str, str, dict[str, dict[str, str]]]]:
    """Every (scenario, ego timestamp, CAV -> files) OpenCOOD's __getitem__ would read; KeyError
    where a CAV lacks the ego's timestamp, as OpenCOOD raises."""
    samples = []
    for scenario, cavs in database.items():
        ego = next(iter(cavs.values()))  # the first CAV folder is the ego
        for timestamp in ego:
            samples.append((scenario, timestamp, {cav: content[timestamp] for cav, content in cavs.items()}))
    return samples


def test_opencood_finds_every_file_of_every_cav_at_every_ego_timestamp(dataset):
    samples = opencood_samples(opencood_index(dataset))
    assert len(samples) == FRAMES  # every frame is one sample, in exactly one folder
    for _, _, cavs in samples:
        assert len(cavs) == 2
        for files in cavs.values():
            for path in files.values():
                assert Path(path).is_file(), path
    assert sorted(int(ts) for _, ts, _ in samples) == list(range(FRAMES))


def test_the_index_fails_on_a_folder_whose_cavs_change(dataset, tmp_path):
    # Every part in one folder, as coperc wrote it before: OpenCOOD's KeyError.
    merged = tmp_path / "train" / "tiny_seed10004"
    for part in sorted(dataset.iterdir()):
        shutil.copytree(part, merged, dirs_exist_ok=True)
    with pytest.raises(KeyError):
        opencood_samples(opencood_index(tmp_path / "train"))


def test_a_new_folder_starts_when_the_cavs_change(dataset):
    folders = sorted(p for p in dataset.iterdir() if p.is_dir())
    assert [p.name for p in folders] == ["tiny_seed10004"] + [f"tiny_seed10004_part{k:04d}"
                                                               for k in range(1, len(folders))]
    assert len(folders) >= 2  # the traffic reset inside the run
    sets = []
    for folder in folders:
        protocol = yaml.safe_load((folder / "data_protocol.yaml").read_text())
        names = sorted(p.name for p in folder.iterdir() if p.is_dir())
        assert names == [cav_folder_name(c) for c in protocol["cav_ids"]]
        assert protocol["cavs"] == len(names) == 2
        sets.append(frozenset(protocol["cav_ids"]))
        stamps = [sorted(x.name for x in (folder / n).glob("*.yaml")) for n in names]
        assert all(s == stamps[0] for s in stamps)  # one fixed set of CAVs at every timestamp
    assert all(a != b for a, b in zip(sets, sets[1:]))


def test_cav_folders_sort_the_same_as_strings_and_numbers(dataset):
    for folder in dataset.iterdir():
        names = [p.name for p in folder.iterdir() if p.is_dir()]
        assert sorted(names) == sorted(names, key=int)
    assert sorted([cav_folder_name(c) for c in (9, 10, 100, 2)]) == ["000002", "000009", "000010", "000100"]
    with pytest.raises(ValueError, match="CAV id -1"):
        cav_folder_name(-1)


def test_loader_reads_padded_and_unpadded_cav_folders_alike(dataset, tmp_path):
    padded = Opv2vDataset(dataset.parent, "train")
    unpadded = tmp_path / "train"
    shutil.copytree(dataset, unpadded)
    for cav in unpadded.glob("*/*"):
        if cav.is_dir():
            cav.rename(cav.parent / str(int(cav.name)))  # real OPV2V's names: "4805"
    plain = Opv2vDataset(tmp_path, "train")
    assert [(k.scenario, k.cav_id, k.timestamp) for k in plain.keys] == \
           [(k.scenario, k.cav_id, k.timestamp) for k in padded.keys]
    assert all(isinstance(k.cav_id, int) for k in padded.keys)
    protocol = yaml.safe_load((dataset / "tiny_seed10004" / "data_protocol.yaml").read_text())
    assert {k.cav_id for k in padded.keys if k.scenario == "tiny_seed10004"} == set(protocol["cav_ids"])


# --- real OPV2V maps --------------------------------------------------------------------------

def real_sample(tmp_path: Path, lit: tuple[int, int]) -> Path:
    """The fixture yaml (real OPV2V: no bev_grid) with blank maps but one lit bev_dynamic pixel."""
    folder = tmp_path / "test" / "2021_08_24_21_29_28" / "4805"
    folder.mkdir(parents=True)
    shutil.copy(FIXTURE / "000069.yaml", folder / "000069.yaml")
    cv2.imwrite(str(folder / "000069_camera0.png"), np.full((60, 80, 3), 90, np.uint8))
    blank = np.zeros((256, 256), np.uint8)
    for name in BEV_FILES + VISIBILITY_FILES:
        cv2.imwrite(str(folder / f"000069_{name}.png"), blank)
    dynamic = blank.copy()
    dynamic[lit] = 255
    cv2.imwrite(str(folder / "000069_bev_dynamic.png"), dynamic)
    return tmp_path


def test_real_opv2v_cells_are_where_opv2vs_rasteriser_put_them(tmp_path):
    row, col, r = 40, 200, 0.390625
    ds = Opv2vDataset(real_sample(tmp_path, (row, col)), "test")
    sample, ann = ds[0], ds.annotation(0)
    # OPV2V (OpenCV drawing, integer pixel = centre): column = y_carla / r + W//2, row = -x / r + H//2.
    x, y_carla = (128 - row) * r, (col - 128) * r
    world = ann.pose @ np.array([x, -y_carla, 0.0, 1.0])  # coperc's vehicle frame has y left
    i, j = np.argwhere(sample["bev"][0].numpy() == 1)[0]
    assert (i, j) == (row, col)  # the pixels are not resampled
    centre = BevGrid(256, 256, r).cell_centres()[i, j]
    placed = sample["pose"].numpy() @ np.array([centre[0], centre[1], 0.0, 1.0])
    assert np.allclose(placed, world, atol=1e-9)
    # Cameras stay where they are in the world; only the frame they are given in moved.
    cam_world = sample["pose"].numpy() @ sample["cam_to_ego"][0].double().numpy()
    assert np.allclose(cam_world, ann.pose @ ann.cam_to_vehicle[0], atol=1e-4)


def test_opv2v_bev_offset_is_half_a_cell_forward_and_left():
    assert np.allclose(opv2v_bev_to_vehicle(256, 256, 0.390625)[:3, 3], [0.1953125, 0.1953125, 0.0])
    assert np.allclose(opv2v_bev_to_vehicle(5, 4, 1.0)[:3, 3], [0.0, 0.5, 0.0])  # odd: W//2 is a centre
