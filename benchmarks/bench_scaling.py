"""How the time of `coperc run` per frame grows with the number of CAVs: 2, 4, 6 and 8.

    python benchmarks/bench_scaling.py [--frames N] [--json FILE] [--plot FILE]
    python benchmarks/bench_scaling.py --plot FILE --from RUN.json ...    # plot rows measured before

Each point is one `benchmarks/bench_run.py` measurement (1 torch thread per agent) of
scenarios/scaling/intersection-cavsN.yaml, the default intersection with N connected vehicles.
Printed per N: milliseconds per frame (1000 / frames per s) and the stages. The plot shows ms
per frame against N, with the straight line through the 2-CAV point and the origin: cost linear
in the CAVs stays on or under it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CAVS = (2, 4, 6, 8)


def measure(cavs: int, frames: int) -> dict:
    """One bench_run row for the scenario with `cavs` CAVs."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "row.json"
        subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_run.py"),
                        str(ROOT / "scenarios" / "scaling" / f"intersection-cavs{cavs}.yaml"),
                        "--frames", str(frames), "--threads", "1", "--json", str(out)], check=True)
        return json.loads(out.read_text())[0]


def plot(rows: list[dict], path: Path) -> None:
    """ms per frame against CAVs, beside the line proportional to the smallest run."""
    rows = sorted(rows, key=lambda r: r["cavs"])
    cavs = [r["cavs"] for r in rows]
    ms = [1000.0 / r["frames_per_s"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(cavs, ms, "o-", label="measured")
    ax.plot([0, cavs[-1]], [0, ms[0] / cavs[0] * cavs[-1]], "--", color="0.5",
            label=f"linear from {cavs[0]} CAVs")
    ax.set_xlabel("CAVs")
    ax.set_ylabel("ms per frame (wall clock)")
    ax.set_xticks(cavs)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("--from", dest="inputs", type=Path, nargs="+", default=None,
                        help="bench_run.py --json files to plot instead of measuring")
    args = parser.parse_args()
    rows = ([json.loads(p.read_text())[0] for p in args.inputs] if args.inputs
            else [measure(n, args.frames) for n in CAVS])
    for r in sorted(rows, key=lambda r: r["cavs"]):
        stages = {k: r[k] for k in ("render_ms", "model_ms", "encode_ms", "fuse_ms", "score_ms") if k in r}
        print(f"{r['cavs']} CAVs: {1000.0 / r['frames_per_s']:.0f} ms per frame ({r['frames_per_s']:.2f} frames/s); {stages}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    if args.plot:
        plot(rows, args.plot)


if __name__ == "__main__":
    main()
