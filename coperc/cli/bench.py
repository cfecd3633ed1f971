"""`coperc bench model` and `coperc bench coop`: benchmarks that print figures (never part of the tests)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from coperc.cli.common import UserError, positive


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench` and its two benchmarks to the command line."""
    p = subparsers.add_parser("bench", help="print figures: model latency (model) or the cooperative benchmark (coop)",
                              description="Benchmarks that print figures. `coperc bench model`: CPU latency and "
                                          "parameters of CVT and TVB for several K and N. `coperc bench coop`: "
                                          "every fusion strategy on a dataset split (Table II's analogue).")
    bench = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    q = bench.add_parser("model", help="CPU inference latency and parameter counts, as ratios",
                         description="CPU inference latency and parameter counts of the CVT baseline and TVB "
                                     "for several K and N, measured in one run, as ratios; the architectures "
                                     "are the shipped checkpoints' (coperc/weights), the weights drawn afresh.")
    q.add_argument("--json", default=None, help="also write the figures to this JSON file")
    q.add_argument("--repeats", type=positive, default=7, help="timed rounds (default 7)")
    q.add_argument("--threads", type=positive, default=1, help="torch threads (default 1)")
    q.set_defaults(run=cmd_bench_model)
    q = bench.add_parser("coop", help="the cooperative benchmark: IoU of every fusion strategy, links, bytes",
                         description="Score no fusion (CVT, TVB), map fusion (mean, max, attention, TVB-BAF "
                                     "across vehicles) and feature fusion (F-Cooper, AttFuse, V2VNet, DiscoNet) "
                                     "on the groups of a dataset split (the first CAV of each timestamp is the "
                                     "ego), under a perfect link, under latency with loss, and against a byte "
                                     "budget per message. Prints markdown tables; see docs/results.md.")
    q.add_argument("--data", required=True, help="OPV2V-layout dataset root (coperc dataset; stride 1 makes "
                                                 "the latency exact)")
    q.add_argument("--split", default="test", choices=("train", "validate", "test"), help="split (default test)")
    q.add_argument("--tvb", default=None,
                   help="single-agent TVB: every agent's encoder and maps (default: the shipped one)")
    q.add_argument("--cvt", default=None,
                   help="CVT baseline for the no-fusion row, or 'none' (default: the shipped one)")
    q.add_argument("--coop", action="append", metavar="NAME[:TAG]=CHECKPOINT",
                   help="a cooperative TVB to score (repeat; several per row are averaged as seeds, the first "
                        "is used for the byte sweep; NAME:TAG makes a row of its own, e.g. attfuse:augmented); "
                        "default: every coperc/weights/coop-NAME.pt")
    q.add_argument("--samples", type=positive, default=10, help="TVB candidates per frame (default 10)")
    q.add_argument("--latency-ms", type=float, default=100.0, help="latency of the degraded link (default 100)")
    q.add_argument("--loss", type=float, default=0.2, help="message loss of the degraded link (default 0.2)")
    q.add_argument("--budgets", type=positive, nargs="*", default=None,
                   metavar="BYTES", help="byte budgets per message for the sweep, besides unlimited "
                                         "(default 100000 30000 10000 3000 1000)")
    q.add_argument("--limit", type=positive, default=None, help="score only the first N groups")
    q.add_argument("--seed", type=int, default=0, help="seed of latent draws and losses (default 0)")
    q.add_argument("--threads", type=positive, default=2, help="torch threads (default 2)")
    q.add_argument("--json", default=None, help="write every figure to this JSON file")
    q.add_argument("--plot", default=None, help="write IoU against bytes per message to this PNG")
    q.set_defaults(run=cmd_bench_coop)


def cmd_bench_model(args: argparse.Namespace) -> int:
    """CPU latency and parameter counts of the CVT baseline and TVB."""
    from coperc.bench import bench_model, format_table

    result = bench_model(repeats=args.repeats, threads=args.threads)
    print(format_table(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def _coop_specs(specs: list[str]) -> list[tuple[str, Path]]:
    """(row, path) of --coop NAME[:TAG]=PATH values."""
    from coperc.models.feature_fusion import KNOWN_FEATURE_FUSIONS

    out = []
    for spec in specs:
        row, sep, path = spec.partition("=")
        if not sep or row.partition(":")[0] not in KNOWN_FEATURE_FUSIONS or not path:
            raise UserError(f"--coop {spec!r}: expected NAME=CHECKPOINT or NAME:TAG=CHECKPOINT with NAME one "
                            f"of {', '.join(KNOWN_FEATURE_FUSIONS)}")
        out.append((row, Path(path)))
    return out


def cmd_bench_coop(args: argparse.Namespace) -> int:
    """The cooperative benchmark: every fusion strategy on a split, under two links and a byte sweep."""
    import torch

    from coperc.data.record import recorded_frame_rate
    from coperc.eval.coop_bench import DEFAULT_BUDGETS, LinkCondition, format_markdown, plot_bytes, run_coop_bench
    from coperc.eval.scoring import load_bench_models, shipped_coop_checkpoints
    from coperc.models.checkpoint import WEIGHTS_DIR

    if not 0.0 <= args.loss < 1.0 or args.latency_ms < 0:
        raise UserError(f"--loss must be in [0, 1) and --latency-ms >= 0, got {args.loss} and {args.latency_ms}")
    torch.set_num_threads(args.threads)
    tvb = args.tvb or str(WEIGHTS_DIR / "tvb.pt")
    cvt = args.cvt or str(WEIGHTS_DIR / "cvt.pt")
    coop = _coop_specs(args.coop) if args.coop else shipped_coop_checkpoints()
    models = load_bench_models(tvb, None if cvt == "none" else cvt, coop)
    if not models.coop:
        print("coperc bench coop: no cooperative checkpoints (coperc/weights/coop-*.pt or --coop): "
              "map fusion only", file=sys.stderr)
    conditions = [LinkCondition("perfect"),
                  LinkCondition(f"{args.latency_ms:g} ms, {100 * args.loss:g} % loss", args.latency_ms, args.loss)]
    budgets = DEFAULT_BUDGETS if args.budgets is None else [None] + sorted(set(args.budgets), reverse=True)
    result = run_coop_bench(args.data, models, split=args.split, samples=args.samples, budgets=budgets,
                            conditions=conditions, limit=args.limit, seed=args.seed,
                            frame_rate=recorded_frame_rate(args.data, args.split))
    coop_paths = {row: [path for path, _ in entries] for row, entries in models.coop.items()}
    result["meta"]["checkpoints"] = {"tvb": tvb, "cvt": cvt, "coop": coop_paths}
    print(format_markdown(result))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_bytes(result, args.plot)
        print(f"wrote {args.plot}")
    return 0
