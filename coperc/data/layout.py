"""The OPV2V camera-track layout on disk: folders, file names, and the grid real OPV2V draws on.

Layout, one folder per connected vehicle (CAV):

    <root>/<split>/<scenario>/data_protocol.yaml
    <root>/<split>/<scenario>/<cav_id>/<ts>.yaml             poses, cameras, nearby vehicles
    <root>/<split>/<scenario>/<cav_id>/<ts>_camera<i>.png    RGB images
    <root>/<split>/<scenario>/<cav_id>/<ts>_bev_{dynamic,static,lane,visibility,visibility_corp}.png

Files keep OPV2V's own conventions (CARLA left-handed frame, degrees, km/h; coperc/data/carla.py
converts). coperc adds one key real loaders ignore, `bev_grid: {cells: [H, W], resolution: r}`;
a file without it (real OPV2V) is read as OPV2V's 256 x 256 grid at 0.390625 m, whose cells are
centred half a cell from coperc's (see `Opv2vDataset` and coperc/data/carla.py).

As OpenCOOD/CoBEVT need (they index every CAV by the first CAV folder's timestamps), every
scenario folder coperc writes holds one fixed set of CAVs at all its timestamps: `coperc dataset`
starts a new folder (`scenario_part_name`) when the set changes or the traffic resets. CAV folders
are the ids zero-padded to 6 digits (`cav_folder_name`), so they sort the same as strings and as
numbers; the loader reads them and real OPV2V's unpadded ones alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from coperc.geometry import BevGrid

OPV2V_GRID = BevGrid(256, 256, 0.390625)
BEV_FILES = ("bev_dynamic", "bev_static", "bev_lane")  # the class order of docs/conventions.md
VISIBILITY_FILES = ("bev_visibility", "bev_visibility_corp")
LIDAR_HEIGHT_M = 1.9  # the virtual LiDAR coperc writes: vehicle centre, OPV2V's usual height
PROTOCOL_FILE = "data_protocol.yaml"


def timestamp_name(index: int) -> str:
    """File stem of a frame: the frame index zero-padded to 6 digits, as OPV2V names them."""
    return f"{index:06d}"


CAV_FOLDER_DIGITS = 6


def cav_folder_name(cav_id: int) -> str:
    """Folder of a CAV: its id zero-padded to 6 digits, so that folders sort the same as strings
    (OpenCOOD) and as numbers. ValueError for an id that does not fit (negative or >= 10**6)."""
    cav_id = int(cav_id)
    if not 0 <= cav_id < 10 ** CAV_FOLDER_DIGITS:
        raise ValueError(f"CAV id {cav_id}: expected 0 to {10 ** CAV_FOLDER_DIGITS - 1} for a "
                         f"{CAV_FOLDER_DIGITS}-digit folder name")
    return f"{cav_id:0{CAV_FOLDER_DIGITS}d}"


def scenario_folder_base(scenario: str, seed: int) -> str:
    """Folder of a scenario's first run of frames at one traffic seed: `<scenario>_seed<S>`
    (`scenario_part_name` names the later ones; `scenario_of_folder` reads the scenario back)."""
    return f"{scenario}_seed{seed}"


def scenario_of_folder(folder: str) -> str:
    """The scenario of a folder named by `scenario_folder_base` or `scenario_part_name`
    ("roundabout_seed12002_part0001" -> "roundabout"); any other name is returned whole."""
    return folder.split("_seed", 1)[0]


def scenario_part_name(base: str, part: int) -> str:
    """Folder of the `part`-th (from 0) run of frames with one fixed set of CAVs in a scenario:
    `base` for the first, then `<base>_part0001`, `<base>_part0002`, ... (sorted as written)."""
    if part < 0:
        raise ValueError(f"part: expected 0 or more, got {part}")
    return base if part == 0 else f"{base}_part{part:04d}"


@dataclass(frozen=True)
class SampleKey:
    """One CAV at one timestamp: where its files are."""

    scenario: str
    cav_id: int
    timestamp: str  # the file stem, e.g. "000069"
    folder: Path

    @property
    def yaml_path(self) -> Path:
        """The sample's annotation file."""
        return self.folder / f"{self.timestamp}.yaml"

    def png(self, name: str) -> Path:
        """The sample's `<ts>_<name>.png` file."""
        return self.folder / f"{self.timestamp}_{name}.png"
