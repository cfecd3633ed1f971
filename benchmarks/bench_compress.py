"""The messages' lossless layer: zstd at several levels against zlib, on the bodies a run compresses.

    python benchmarks/bench_compress.py [SCENARIO] [--frames N] [--levels 1 3 6 9] [--json FILE]

The scenario's world and every CAV's `VehicleNode` run for a few frames in this process (one
thread), and every body their link-budget fits hand to the zstd layer is kept. Each compressor
then compresses all of them, by input size: the milliseconds it would add per vehicle and frame,
and its total output against zlib at level 6 (the layer before zstd). The budget fits sizes,
so an output 1 % smaller sends about 1 % more at a tight link; the time is what a vehicle pays.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from pathlib import Path

import torch
import zstandard

import coperc.comm.codecs as codecs
from coperc.config import load_scenario
from coperc.models.checkpoint import load
from coperc.runtime.run import checkpoint_of
from coperc.runtime.vehicle import VehicleNode
from coperc.sim.world import World

SIZES = ((0, 4096), (4096, 32768), (32768, 1 << 40))


def collect_bodies(scenario: str, frames: int) -> tuple[list[bytes], int]:
    """Every inner body the vehicles compress over `frames` frames, and the vehicle-frames they came from."""
    scn = load_scenario(scenario)
    checkpoint = load(checkpoint_of(scn))
    world = World(scn)
    vehicles = [VehicleNode(scn, checkpoint, "bench", slot, send_own=slot == scn.cavs.ego,
                            send_levels=slot != scn.cavs.ego) for slot in range(scn.cavs.count)]
    bodies: list[bytes] = []
    compress = codecs._compress

    def keep(inner: bytes, max_bytes: int | None) -> bytes | None:
        bodies.append(bytes(inner))
        return compress(inner, max_bytes)

    codecs._compress = keep
    try:
        vehicle_frames = 0
        for _ in range(frames):
            frame = world.step()
            vehicle_frames += sum(vehicle.step(frame) is not None for vehicle in vehicles)
    finally:
        codecs._compress = compress
    return bodies, vehicle_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?",
                        default=str(Path(__file__).parents[1] / "scenarios" / "intersection.yaml"))
    parser.add_argument("--frames", type=int, default=5, help="frames whose bodies are collected (default 5)")
    parser.add_argument("--levels", type=int, nargs="+", default=[1, 3, 6, 9], help="zstd levels to time")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    bodies, vehicle_frames = collect_bodies(args.scenario, args.frames)
    compressors = {"zlib-6": lambda b: zlib.compress(b, 6)}
    compressors.update({f"zstd-{level}": zstandard.ZstdCompressor(level=level).compress for level in args.levels})
    print(f"{len(bodies)} bodies, {sum(map(len, bodies)) / 1e6:.1f} MB, from {vehicle_frames} vehicle-frames")
    result = {"scenario": args.scenario, "bodies": len(bodies), "vehicle_frames": vehicle_frames, "by_size": []}
    for lo, hi in SIZES:
        group = [b for b in bodies if lo <= len(b) < hi]
        if not group:
            continue
        row = {"inputs_bytes": [lo, hi], "count": len(group), "compressors": {}}
        for name, compress in compressors.items():
            started = time.perf_counter()
            size = sum(len(compress(b)) for b in group)
            row["compressors"][name] = {"ms_per_vehicle_frame": 1e3 * (time.perf_counter() - started) / vehicle_frames,
                                        "bytes": size}
        reference = row["compressors"]["zlib-6"]["bytes"]
        print(f"inputs of {lo} to {hi} bytes ({len(group)}): " + ", ".join(
            f"{name} {c['ms_per_vehicle_frame']:.2f} ms, size {c['bytes'] / reference:.3f}"
            for name, c in row["compressors"].items()))
        result["by_size"].append(row)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
