"""Frames per second of the simulated world: traffic step + every camera of every CAV + BEV truth.

    python benchmarks/bench_sim.py [SCENARIO] [--frames N] [--json FILE]

Prints the total rate (world step + `Sensors.observe`, per frame) and where the time goes
(world step, rendering timed on its own, ground truth = observing minus rendering). The
target for the default scenario (4 CAVs x 4 cameras) is at least 20 frames/s on a 2-core CPU,
so that dataset generation and `coperc run` are never bound by rendering.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from coperc.config import load_scenario
from coperc.sim.render import Renderer
from coperc.sim.sensors import Sensors
from coperc.sim.world import World


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(Path(__file__).parents[1] / "scenarios" / "intersection.yaml"))
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    scn = load_scenario(args.scenario)
    world, sensors = World(scn), Sensors(scn)
    # A second renderer with its own ground-window cache times rendering alone, so that the
    # pipeline's own renderer pays for every window it builds, as it does in a dataset export.
    probe = Renderer(sensors.rig, scn.cameras.max_distance, scn.seed)
    for frame in world.frames(args.warmup):
        sensors.observe(frame)
        for cav in frame.cav_ids:
            probe.render(frame, cav)
    step_t, observe_t, render_t = [], [], []
    for _ in range(args.frames):
        t0 = time.perf_counter()
        frame = world.step()
        t1 = time.perf_counter()
        sensors.observe(frame)            # the full pipeline as datasets use it
        t2 = time.perf_counter()
        views = [probe.render(frame, cav) for cav in frame.cav_ids]
        t3 = time.perf_counter()
        step_t.append(t1 - t0)
        observe_t.append(t2 - t1)
        render_t.append(t3 - t2)
    world.close()
    cavs = len(frame.cav_ids)
    result = {
        "scenario": str(args.scenario),
        "frames": args.frames,
        "cavs": cavs,
        "cameras_per_cav": len(views[0].images),
        "image": [scn.cameras.height, scn.cameras.width],
        "bev_cells": scn.bev.cells,
        "world_step_ms": 1e3 * float(np.mean(step_t)),
        "render_ms_per_cav": 1e3 * float(np.mean(render_t)) / cavs,
        # Observing is rendering plus ground truth (BEV, visibility): the rest is ground truth.
        "ground_truth_ms_per_cav": 1e3 * (float(np.mean(observe_t)) - float(np.mean(render_t))) / cavs,
        "frames_per_s": 1.0 / (float(np.mean(step_t)) + float(np.mean(observe_t))),
    }
    for key, value in result.items():
        print(f"{key:>24}: {value:.2f}" if isinstance(value, float) else f"{key:>24}: {value}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
