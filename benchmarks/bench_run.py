"""End-to-end frames/s of `coperc run` and where the time goes, for 1 and 2 torch threads per agent.

    python benchmarks/bench_run.py [SCENARIO] [--frames N] [--threads 1 2] [--json FILE]

Each setting is a full run (world + one process per CAV + ego on the embedded Zenoh bus) into a
temporary folder; the figures come from its results.json: frames/s after the first frame,
whole-run wall time, and per frame the milliseconds of render, model, encode and bus (per
vehicle, averaged) and fuse and score (at the ego).

Beside each run, `coperc bench model`'s latency of the same TVB (the scenario's samples, K = 4,
the same threads) on the idle machine, and the in-run model time over it (`model_over_bench`):
what sharing the cores with five other processes costs a vehicle's model. The bench also
computes the candidates' spread, which the vehicles skip (about 1 ms at N = 30), so the ratio is
if anything a little low.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from coperc.bench import bench_model
from coperc.config import load_scenario
from coperc.runtime.run import run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(Path(__file__).parents[1] / "scenarios" / "intersection.yaml"))
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    scn = load_scenario(args.scenario)
    rows = []
    for threads in args.threads:
        with tempfile.TemporaryDirectory() as tmp:
            started = time.perf_counter()
            report = run(scn, args.scenario, Path(tmp) / "run", args.frames, threads=threads)
            total = time.perf_counter() - started
            results = json.loads((report.parent / "results.json").read_text())
        alone = bench_model(flow_steps=(4,), samples=(scn.model.samples,), threads=threads,
                            scenario=args.scenario)["latency_ms"][f"tvb_k4_n{scn.model.samples}"]
        rows.append({"threads_per_agent": threads, "frames": args.frames, "cavs": scn.cavs.count,
                     "run_seconds": total, "frames_per_s": results["wall_clock"]["frames_per_s"],
                     **{k: round(v, 1) for k, v in results["timing"].items()},
                     "bench_model_ms": round(alone, 1),
                     "model_over_bench": round(results["timing"]["model_ms"] / alone, 2),
                     "bus_latency_ms": results["bus"]["latency_ms"]})
        print(json.dumps(rows[-1]))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
