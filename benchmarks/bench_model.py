"""CPU inference latency and parameter counts of TVB (K x N) against the CVT baseline.

    python benchmarks/bench_model.py [--repeats R] [--threads T] [--image-size H W] [--no-context] [--tvb-from CKPT] [--json FILE] [--default-allocator]

Eval mode, torch.inference_mode, batch 1, the architectures of the shipped tvb.pt and cvt.pt (4 cameras of 96x128
unless --image-size says otherwise, BEV 128x128; --no-context times both without their decoders'
context blocks, the architecture of the sixth-stage TVB and the fourth-stage CVT; --tvb-from times
another TVB checkpoint's architecture instead of the shipped one's, beside the same CVT). Reports TVB(K=4, N=30) / CVT (target <= 1.84, the paper's 35 against 19 FPS), N=30 / N=1 (<= 1.15) and
K=6 / K=0 (<= 1.05). The flow does not run at inference, so K changes parameters only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from coperc.bench import bench_model, format_table, shipped_configs
from coperc.models.checkpoint import load


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--image-size", type=int, nargs=2, default=(96, 128), metavar=("H", "W"),
                        help="camera image height and width in pixels (default 96 128, the default rig's)")
    parser.add_argument("--no-context", action="store_true",
                        help="CVT and TVB without their decoders' context blocks (context_dilations: []), to time what they cost")
    parser.add_argument("--tvb-from", type=Path, default=None, metavar="CKPT",
                        help="time the architecture of this TVB checkpoint instead of the shipped tvb.pt's")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--default-allocator", action="store_true",
                        help="leave the C library's allocator as it is (coperc keeps freed memory: coperc/allocator.py)")
    args = parser.parse_args()
    if min(args.image_size) < 32:
        parser.error(f"--image-size: expected at least 32 x 32 pixels (the backbone's coarsest stride), got {args.image_size}")
    configs = shipped_configs()
    if args.tvb_from:
        configs["tvb"] = load(args.tvb_from).config
    result = bench_model(repeats=args.repeats, warmup=args.warmup, threads=args.threads,
                         image_hw=tuple(args.image_size), keep_memory=not args.default_allocator,
                         overrides={"context_dilations": ()} if args.no_context else None, configs=configs)
    print(format_table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
