"""What each stage of `coperc run` costs a core: milliseconds per frame, one thread, nothing beside it.

    python benchmarks/bench_stages.py [SCENARIO] [--frames N] [--warmup N] [--copies N] [--json FILE]

The world, every CAV's `VehicleNode` and the ego's `EgoNode` run in this one process, one after
the other, on the scenario's frames, with the messages going through the wire format (encoded by
the vehicles, decoded for the ego) but no bus and no other process. Each figure is therefore
what the stage costs on its own. Set beside `bench_run.py`'s in-run figures, the ratio is what
six processes sharing the machine add. The sum over every stage of a frame, divided by the
cores, is the least wall time a frame can take when the processes keep every core busy.
Signing and checking messages (the bus's authentication) and the bus itself are not included.

That least time assumes the cores add up, and they need not: cores that share a memory bus slow
each other down on this memory-heavy work. `--copies 2` runs two copies at once and reports what
each frame cost them and the frames/s the machine really gives this work (copies x 1000 / the
copies' mean ms per frame).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import torch

from coperc.comm.keys import OWN_LEVEL
from coperc.comm.wire import decode_message
from coperc.config import load_scenario
from coperc.models.checkpoint import load
from coperc.runtime.ego import EgoNode
from coperc.runtime.inbox import MAX_BODY_BYTES
from coperc.runtime.run import build_run_strategies, checkpoint_of
from coperc.runtime.sweep import LinkSweep
from coperc.runtime.vehicle import VehicleNode
from coperc.sim.world import World

RUN = "bench"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?",
                        default=str(Path(__file__).parents[1] / "scenarios" / "intersection.yaml"))
    parser.add_argument("--frames", type=int, default=20, help="frames measured (default 20)")
    parser.add_argument("--warmup", type=int, default=3, help="frames run first and not measured (default 3)")
    parser.add_argument("--copies", type=int, default=1,
                        help="run this many copies at once, to measure what the cores give together (default 1)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.copies > 1:
        run_copies(args)
        return
    torch.set_num_threads(1)

    scn = load_scenario(args.scenario)
    checkpoint = load(checkpoint_of(scn))
    world = World(scn)
    ego_slot = scn.cavs.ego
    vehicles = [VehicleNode(scn, checkpoint, RUN, slot, send_own=slot == ego_slot, send_levels=slot != ego_slot)
                for slot in range(scn.cavs.count)]
    ego = EgoNode(scn, build_run_strategies(scn, checkpoint.model), LinkSweep.of(scn))
    per_vehicle: Counter = Counter()   # summed over vehicles and measured frames
    ego_ms: Counter = Counter()
    measured = 0
    for index in range(args.warmup + args.frames):
        timed = index >= args.warmup
        if index == args.warmup:   # the per-strategy counters of the warm-up frames, left out below
            warm_ms, warm_calls = Counter(ego.fuse_ms), Counter(ego.fuse_calls)
        started = time.perf_counter()
        frame = world.step()
        world_ms = 1e3 * (time.perf_counter() - started)
        received, own, sent = {}, {}, 0
        for vehicle in vehicles:
            out = vehicle.step(frame)
            if out is None:
                continue
            sent += 1
            started = time.perf_counter()
            messages = {f"{level}/{kind.name.lower()}":
                        decode_message(data, expected_run=RUN, max_body_bytes=MAX_BODY_BYTES)
                        for kind, level, data in out.messages}
            decode_ms = 1e3 * (time.perf_counter() - started)
            if timed:
                per_vehicle.update(out.timing_ms)
                ego_ms["decode_ms"] += decode_ms   # the ego's inbox decodes every message
            if vehicle.slot == ego_slot:
                own = messages
            else:
                received[out.cav_id] = {k: m for k, m in messages.items() if not k.startswith(OWN_LEVEL)}
        before = Counter(ego.timing_ms)
        own_features = own.get(f"{OWN_LEVEL}/features")
        ego.step(frame, frame.cav_ids[ego_slot], own[f"{OWN_LEVEL}/candidates"].array,
                 own[f"{OWN_LEVEL}/confidence"].array, received,
                 None if own_features is None else own_features.array)
        if timed:
            measured += 1
            ego_ms["world_ms"] += world_ms
            ego_ms.update(Counter({k: v - before[k] for k, v in ego.timing_ms.items()}))
            per_vehicle["vehicles"] += sent

    cavs = per_vehicle.pop("vehicles") / measured
    vehicle = {k: v / measured / cavs for k, v in sorted(per_vehicle.items())}
    ego_side = {k: v / measured for k, v in sorted(ego_ms.items())}
    cpu_ms = cavs * sum(vehicle.values()) + sum(ego_side.values())
    by_strategy = {s.name: {"ms": (ego.fuse_ms[s.name] - warm_ms[s.name]) / measured,
                            "calls": (ego.fuse_calls[s.name] - warm_calls[s.name]) / measured} for s in ego.strategies}
    result = {"scenario": args.scenario, "frames": measured, "cavs": cavs,
              "per_vehicle_ms": vehicle, "ego_ms": ego_side, "fuse_by_strategy": by_strategy,
              "cpu_ms_per_frame": cpu_ms,
              "fastest_frames_per_s": {f"{cores}_cores": 1e3 * cores / cpu_ms for cores in (1, 2)}}
    print(f"{args.scenario}: {measured} frames, {cavs:g} CAVs, one thread, one process")
    print("per vehicle, ms per frame: " + ", ".join(f"{k[:-3]} {v:.1f}" for k, v in vehicle.items()))
    print("ego, ms per frame:         " + ", ".join(f"{k[:-3]} {v:.1f}" for k, v in ego_side.items()))
    print("fuse by strategy, ms per frame (fusions): "
          + ", ".join(f"{k} {v['ms']:.0f} ({v['calls']:.1f})" for k, v in by_strategy.items()))
    print(f"CPU per frame {cpu_ms:.0f} ms: at best {result['fastest_frames_per_s']['2_cores']:.2f} frames/s on "
          f"2 cores kept busy, if the cores add up (--copies 2 measures whether they do)")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


def run_copies(args: argparse.Namespace) -> None:
    """Start `args.copies` copies of this benchmark together and report their CPU per frame."""
    with tempfile.TemporaryDirectory() as tmp:
        outs = [Path(tmp) / f"copy{k}.json" for k in range(args.copies)]
        procs = [subprocess.Popen([sys.executable, __file__, args.scenario, "--frames", str(args.frames),
                                   "--warmup", str(args.warmup), "--json", str(out)], stdout=subprocess.DEVNULL)
                 for out in outs]
        if any(proc.wait() != 0 for proc in procs):
            raise SystemExit("bench_stages: a copy failed")
        copies = [json.loads(out.read_text()) for out in outs]
    per_copy = [c["cpu_ms_per_frame"] for c in copies]
    mean = sum(per_copy) / len(per_copy)
    result = {"copies": args.copies, "cpu_ms_per_frame_per_copy": per_copy,
              "frames_per_s_together": 1e3 * args.copies / mean, "copy_results": copies}
    print(f"{args.copies} copies at once: CPU per frame " + " / ".join(f"{ms:.0f}" for ms in per_copy)
          + f" ms: the machine gives this work {result['frames_per_s_together']:.2f} frames/s")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
