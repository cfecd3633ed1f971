"""`coperc eval`: score a checkpoint on a dataset split."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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
        for weather, part in figures.get("by_weather", {}).items():
            print(f"  {weather} ({part['frames']} frames): per-frame " + ", ".join(
                f"{k} {v:.3f}" for k, v in part["iou_opv2v"].items() if v is not None) + f"; ECE {part['ece']:.4f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.pictures:
        drawn = write_bev_pictures(models, split, args.pictures, args.pictures_count, samples=args.samples,
                                   seed=args.seed, device=device)
        print(f"wrote {drawn} pictures to {args.pictures}")
    return 0
