"""`coperc eval`: score a checkpoint on a dataset split; `coperc compare`: two scored models, paired."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

from coperc.cli.common import UserError, non_negative, positive, torch_device


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `eval` to the command line."""
    p = subparsers.add_parser("eval", help="score a checkpoint: IoU (per frame and accumulated), ECE, GED^2",
                              description="Score CHECKPOINT on DATA/SPLIT: per-class IoU at threshold 0.5 "
                                          "both OPV2V-style (per frame, averaged) and CVT-style (accumulated "
                                          "over the split), expected calibration error, and candidate "
                                          "diversity (GED^2) for TVB.")
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="a .pt file written by coperc train")
    p.add_argument("--data", required=True, help="dataset root")
    p.add_argument("--split", default="test", help="split to score (default test)")
    p.add_argument("--samples", type=positive, default=None,
                   help="TVB candidates per frame (default: the checkpoint's config, 30)")
    p.add_argument("--baseline", default=None, help="a CVT checkpoint scored beside it and drawn in the pictures")
    p.add_argument("--json", default=None, help="write every figure to this JSON file")
    p.add_argument("--pictures", default=None,
                   help="folder for BEV pictures (ground truth, CVT, candidates, fused, uncertainty)")
    p.add_argument("--pictures-count", type=positive, default=6, help="how many samples to draw (default 6)")
    p.add_argument("--limit", type=positive, default=None, help="score only the first LIMIT samples")
    p.add_argument("--fuse", choices=("model", "mean"), default="model",
                   help="how TVB fuses its candidates: as trained (BAF), or their plain mean (the ablation)")
    p.add_argument("--seed", type=non_negative, default=0, help="seed of the latent draws (default 0)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where to run (default cpu)")
    p.set_defaults(run=cmd_eval)

    p = subparsers.add_parser(
        "compare", help="two scored models on the same frames: the IoU difference and its 95 %% interval",
        description="Compare two models that `coperc eval --json` scored on the same traffic: per class "
                    "the difference of their IoUs (per frame and accumulated), with a 95 % interval from a "
                    "paired bootstrap over the frames both scored, and whether one is ahead beyond it. Frames "
                    "pair up by sample name, so the same traffic written twice (another image size) pairs too. "
                    "With one file, its two models (`coperc eval CHECKPOINT --baseline B`) are compared; with "
                    "two, the first model of each.")
    p.add_argument("files", nargs="+", metavar="EVAL_JSON", help="one or two files written by coperc eval --json")
    p.add_argument("--resamples", type=positive, default=1000, help="bootstrap resamples (default 1000)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.set_defaults(run=cmd_compare)


def cmd_eval(args: argparse.Namespace) -> int:
    """Score a checkpoint on a split; optionally write JSON and BEV pictures."""
    from coperc.data.memory import SplitInMemory
    from coperc.eval.evaluate import evaluate
    from coperc.eval.scoring import require_grid, trivial_all_road_iou, use_candidate_mean, write_bev_pictures
    from coperc.models.checkpoint import load

    device = torch_device(args.device)
    paths = [args.checkpoint] + ([args.baseline] if args.baseline else [])
    models = [load(path, map_location=device) for path in paths]
    split = SplitInMemory.load(args.data, args.split, limit=args.limit)
    if args.fuse == "mean":
        if models[0].kind == "cvt":
            raise UserError("--fuse mean: a CVT checkpoint has no candidates to fuse")
        use_candidate_mean(models[0].model)
    for loaded, path in zip(models, paths):
        require_grid(loaded, path, split, f"{args.data}/{args.split}")
    report = {"data": str(args.data), "split": args.split, "samples": args.samples, "fuse": args.fuse, "models": {},
              "trivial_all_road_iou": trivial_all_road_iou(split)}
    print(f"trivial all-road drivable IoU: per-frame {report['trivial_all_road_iou']['opv2v']:.3f}, "
          f"accumulated {report['trivial_all_road_iou']['cvt']:.3f}")
    for loaded, path in zip(models, paths):
        figures = evaluate(loaded.model, split, samples=args.samples, seed=args.seed, device=device,
                           label_text=f"eval {loaded.kind}")
        report["models"][str(path)] = {"kind": loaded.kind, **figures}
        print(f"{path} ({loaded.kind}): IoU accumulated " + ", ".join(
            f"{k} {v:.3f}" for k, v in figures["iou_cvt"].items() if v is not None)
              + "; per-frame " + ", ".join(f"{k} {v:.3f}" for k, v in figures["iou_opv2v"].items() if v is not None)
              + f"; ECE {figures['ece']:.4f}" + (f"; GED2 {figures['ged2']:.3f}" if "ged2" in figures else ""))
        curve = figures["by_threshold"]
        peaks = []
        for name, values in curve["iou_cvt"].items():
            known = [(v, t) for v, t in zip(values, curve["thresholds"]) if v is not None]
            if known:
                best, at = max(known)
                peaks.append(f"{name} {best:.3f} at {at:g}")
        print("  accumulated IoU at its best threshold: " + ", ".join(peaks) + " (by_threshold in the JSON)")
        scenarios = figures.get("by_scenario", {})
        parts = {**(scenarios if len(scenarios) > 1 else {}), **figures.get("by_weather", {})}
        for label, part in parts.items():
            print(f"  {label} ({part['frames']} frames): per-frame " + ", ".join(
                f"{k} {v:.3f}" for k, v in part["iou_opv2v"].items() if v is not None) + f"; ECE {part['ece']:.4f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(report_json(report))
        print(f"wrote {args.json}")
    if args.pictures:
        drawn = write_bev_pictures(models, split, args.pictures, args.pictures_count, samples=args.samples,
                                   seed=args.seed, device=device)
        print(f"wrote {drawn} pictures to {args.pictures}")
    return 0


def report_json(report: dict[str, Any]) -> str:
    """The report as indented JSON, with each (tp, fp, fn) triple of "per_frame" on one line."""
    return re.sub(r"\[\s+(-?\d+),\s+(-?\d+),\s+(-?\d+)\s+\]", r"[\1, \2, \3]", json.dumps(report, indent=2)) + "\n"


def _scored_models(path: str) -> list[Any]:
    """The ScoredFrames of every model in one `coperc eval --json` file (UserError naming what is wrong)."""
    import numpy as np

    from coperc.eval.compare import ScoredFrames

    file = Path(path)
    if not file.is_file():
        raise UserError(f"{path}: no such file")
    try:
        report = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UserError(f"{path}: not a readable JSON file ({err})") from err
    models = report.get("models") if isinstance(report, dict) else None
    if not isinstance(models, dict) or not models:
        raise UserError(f"{path}: not written by coperc eval --json (no \"models\")")
    scored = []
    for name, figures in models.items():
        frames = figures.get("per_frame") if isinstance(figures, dict) else None
        if not isinstance(frames, dict) or "names" not in frames or "counts" not in frames:
            raise UserError(f"{path}: model {name} has no per-frame counts; score it again with this "
                            "version's coperc eval --json")
        counts = np.asarray(frames["counts"], dtype=np.int64)
        if counts.ndim != 3 or counts.shape[2] != 3 or len(counts) != len(frames["names"]):
            raise UserError(f"{path}: model {name}: per_frame counts must be (frames, classes, 3) with one "
                            f"name per frame, got shape {counts.shape} for {len(frames['names'])} names")
        scored.append(ScoredFrames(f"{name} ({path})", [str(n) for n in frames["names"]], counts))
    return scored


def cmd_compare(args: argparse.Namespace) -> int:
    """Print (and optionally write) the paired IoU differences of two scored models."""
    from coperc.eval.compare import pair, paired_difference, verdict
    from coperc.eval.evaluate import finite_or_none
    from coperc.sim.bev import CLASS_NAMES

    if len(args.files) > 2:
        raise UserError(f"compare: expected one or two eval JSON files, got {len(args.files)}")
    if len(args.files) == 1:
        models = _scored_models(args.files[0])
        if len(models) != 2:
            raise UserError(f"{args.files[0]}: holds {len(models)} model(s); one file is compared only when it "
                            "holds two (coperc eval CHECKPOINT --baseline B), else give two files")
        a, b = models
    else:
        a, b = (_scored_models(path)[0] for path in args.files)
    try:
        counts_a, counts_b, names = pair(a, b)
    except ValueError as err:
        raise UserError(str(err)) from err
    if counts_a.shape[1] != len(CLASS_NAMES):
        raise UserError(f"{a.label}: {counts_a.shape[1]} classes, expected {len(CLASS_NAMES)} ({', '.join(CLASS_NAMES)})")
    diff = paired_difference(counts_a, counts_b, resamples=args.resamples)
    print(f"A = {a.label}\nB = {b.label}\n{len(names)} frames paired by name (A scored {len(a.names)}, "
          f"B {len(b.names)}); A - B with its 95 % interval, a paired bootstrap of {args.resamples} resamples")
    out: dict[str, Any] = {"a": a.label, "b": b.label, "frames": len(names), "resamples": args.resamples}
    for way, title in (("opv2v", "per frame"), ("cvt", "accumulated")):
        print(f"  {title}:")
        out[way] = {}
        for name, (value, low, high) in zip(CLASS_NAMES, diff[way]):
            said = verdict(value, low, high, "A", "B")
            out[way][name] = {"difference": finite_or_none(value), "ci95": [finite_or_none(low), finite_or_none(high)],
                              "verdict": said}
            print(f"    {name:9s} {value:+.4f} [{low:+.4f}, {high:+.4f}]  {said}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
