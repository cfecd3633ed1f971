"""`coperc train`: train TVB, the CVT baseline or a cooperative TVB."""

from __future__ import annotations

import argparse
from pathlib import Path

from coperc.cli.common import torch_device


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `train` to the command line."""
    p = subparsers.add_parser("train", help="train TVB or the CVT baseline on an OPV2V-layout dataset",
                              description="Train the model a training config (configs/*.yaml) describes on "
                                          "DATA/train, validating on DATA/validate. OUT gets log.jsonl, "
                                          "curves.png, last.pt (for --resume) and best.pt (weights to ship). "
                                          "With --fusion, a cooperative TVB is trained on groups of CAVs "
                                          "(by default the ego and up to 4 peers within 70 m) whose BEV "
                                          "features it fuses.")
    p.add_argument("--config", required=True, help="training config YAML (see configs/)")
    p.add_argument("--data", required=True, help="dataset root with train/ and validate/ splits")
    p.add_argument("--out", required=True, help="output folder for logs and checkpoints")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where to train (default cpu)")
    p.add_argument("--fusion", default=None, metavar="NAME",
                   help="train a cooperative TVB with this feature fusion: fcooper, attfuse, v2vnet or "
                        "disconet (overrides the config's `fusion`)")
    p.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                   help="start from the weights of this TVB checkpoint (overrides the config's `init_from`)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of initialisation, batch order and latent draws (overrides the config's `seed`)")
    cache = p.add_mutually_exclusive_group()
    cache.add_argument("--feature-cache", default=None, metavar="DIR", type=Path,
                       help="with --fusion and the encoder frozen: keep the groups and their encoder "
                            "features in DIR, so that the next fusion trained over the same TVB and data "
                            "skips minutes of reading and encoding (default: $XDG_CACHE_HOME/coperc/"
                            "features or ~/.cache/coperc/features; about 0.35 MB a group at the default sizes)")
    cache.add_argument("--no-feature-cache", action="store_true",
                       help="read and encode the groups anew, writing no cache")
    p.set_defaults(run=cmd_train)

    p = subparsers.add_parser("average", help="average the weights of checkpoints trained from one start",
                              description="Write to OUT the mean of the weights of two or more checkpoints "
                                          "(a model soup): runs of one training stage from one start that "
                                          "differ only in --seed. Their mean is usually at least as good on "
                                          "held-out data as the best of them (docs/model-card.md measures "
                                          "it); score it with `coperc eval` before you ship it. The "
                                          "checkpoints must hold one model: kind, config, fusion and frozen "
                                          "base.")
    p.add_argument("checkpoints", nargs="+", metavar="CHECKPOINT", help="the checkpoints to average (two or more)")
    p.add_argument("--out", required=True, help="the checkpoint to write")
    p.set_defaults(run=cmd_average)


def cmd_train(args: argparse.Namespace) -> int:
    """Train TVB, the CVT baseline or a cooperative TVB (--fusion) on an OPV2V-layout dataset."""
    from coperc.data.feature_cache import default_cache_dir
    from coperc.train import load_train_config, train

    device = torch_device(args.device)
    config = load_train_config(args.config, {"fusion": args.fusion, "init_from": args.init_from, "seed": args.seed})
    cache = None if args.no_feature_cache else args.feature_cache or default_cache_dir()
    best = train(config, args.data, args.out, resume=args.resume, device=device, feature_cache=cache)
    iou = best.get("iou_cvt", {})
    print(f"best validation step {best.get('step')}: IoU " + ", ".join(
        f"{k} {v:.3f}" for k, v in iou.items() if v is not None) + f"; weights in {Path(args.out) / 'best.pt'}")
    return 0


def cmd_average(args: argparse.Namespace) -> int:
    """Average the weights of checkpoints trained from one start into --out."""
    from coperc.models.average import average_checkpoints

    average_checkpoints(args.checkpoints, args.out)
    print(f"wrote {args.out}: the mean of {len(args.checkpoints)} checkpoints")
    return 0
