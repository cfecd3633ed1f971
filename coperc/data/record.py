"""Scenarios simulated and recorded: a split of an OPV2V-layout dataset (`coperc dataset`), one
frame with what every CAV senses in it (`coperc show`), and the rate a recorded dataset was
simulated at (read back by `coperc bench coop`).

OpenCOOD indexes every CAV of a scenario folder by the first CAV's timestamps, so a recorded
split starts a new folder (`<scenario>_seed<S>_part<k>`, see `scenario_part_name`) whenever the
traffic resets or the set of CAVs changes: each folder holds one fixed set of CAVs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import yaml

from coperc.config import Scenario
from coperc.data.layout import scenario_folder_base, scenario_part_name
from coperc.data.splits import split_seed
from coperc.data.writer import write_frame, write_protocol
from coperc.progress import progress
from coperc.sim.sensors import CavObservation, Sensors
from coperc.sim.world import World, WorldFrame

DEFAULT_FRAME_RATE_HZ = 10.0   # what a dataset whose protocol files name no rate was simulated at


@dataclass(frozen=True)
class RecordedSplit:
    """The scenario folders a recorded split was written to, in order; `base` is the first's name."""

    base: str
    folders: list[str]


def record_split(scenario: Scenario, out: str | Path, split: str, frames: int, *, stride: int = 1,
                 seed: int | None = None, aux_labels: bool = False,
                 warn: Callable[[str], None] = lambda message: None) -> RecordedSplit:
    """Simulate `scenario` and write `frames` frames (every `stride`-th simulated one) to
    OUT/SPLIT in the OPV2V camera-track layout.

    seed: the traffic and appearance seed (default: the split's own, `split_seed`).
    aux_labels: also write each camera's per-pixel depth and class images.
    warn: told, once, when a frame has fewer CAVs than `cavs.count` (the road has no more vehicles).
    """
    seed = split_seed(scenario.seed, split) if seed is None else seed
    scenario = dataclasses.replace(scenario, seed=seed)
    base = scenario_folder_base(scenario.name, seed)
    total = frames * stride
    world, sensors = World(scenario), Sensors(scenario)
    folders: list[str] = []
    current: tuple[int, frozenset[int]] | None = None  # (episode, CAV ids) of the open folder
    short = False
    try:
        for frame in progress(world.frames(total), total, f"{base} {split}"):
            if frame.index % stride:
                continue
            if (frame.episode, frozenset(frame.cav_ids)) != current:
                current = (frame.episode, frozenset(frame.cav_ids))
                folders.append(scenario_part_name(base, len(folders)))
                write_protocol(out, split, folders[-1], scenario, cav_ids=tuple(frame.cav_ids))
            if len(frame.cav_ids) < scenario.cavs.count and not short:
                short = True
                warn(f"frame {frame.index} has {len(frame.cav_ids)} CAVs, fewer than cavs.count "
                     f"{scenario.cavs.count}: the road has no more vehicles")
            write_frame(out, split, folders[-1], frame, sensors.observe(frame), scenario.comm.range_m,
                        aux_labels=aux_labels)
    finally:
        world.close()
    return RecordedSplit(base, folders)


def frame_at(scenario: Scenario, index: int) -> tuple[WorldFrame, dict[int, CavObservation]]:
    """Frame `index` of `scenario`'s traffic (simulated from the start) and what each CAV senses."""
    world = World(scenario)
    try:
        for frame in world.frames(index + 1):
            pass
    finally:
        world.close()
    return frame, Sensors(scenario).observe(frame)


def recorded_frame_rate(data: str | Path, split: str) -> float:
    """The simulation rate a coperc dataset split records in its data_protocol.yaml files (the
    first that names one), or `DEFAULT_FRAME_RATE_HZ`."""
    for protocol in sorted(Path(data, split).glob("*/data_protocol.yaml")):
        rate = (yaml.safe_load(protocol.read_text()) or {}).get("frame_rate_hz")
        if isinstance(rate, (int, float)) and rate > 0:
            return float(rate)
    return DEFAULT_FRAME_RATE_HZ
