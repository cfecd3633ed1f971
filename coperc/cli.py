"""The `coperc` command line: one subcommand per job, each with its own --help.

User errors (a bad scenario, a missing file) print one line `coperc: error: ...` and exit 2;
only bugs show a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

SPLIT_SEED_OFFSET = {"train": 0, "validate": 1000, "test": 2000}


class UserError(Exception):
    """A problem with what the user asked for; printed without a traceback."""


def _load(path: str):
    from coperc.config import ScenarioError, load_scenario

    try:
        return load_scenario(path)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


def cmd_validate(args: argparse.Namespace) -> int:
    """Check scenario files; print a one-line summary of each."""
    for path in args.files:
        scn = _load(path)
        print(f"{path}: ok — {scn.env.id}, {scn.cavs.count} CAVs, {len(scn.cameras.mounts)} cameras "
              f"{scn.cameras.width}x{scn.cameras.height}, BEV {scn.bev.cells}x{scn.bev.cells} "
              f"at {scn.bev.resolution} m, {len(scn.occluders)} occluders, {scn.frame_rate} Hz")
    return 0


def cmd_dataset(args: argparse.Namespace) -> int:
    """Simulate a scenario and write an OPV2V camera-track folder."""
    import dataclasses

    from coperc.data.opv2v import write_frame, write_protocol
    from coperc.progress import progress
    from coperc.sim.sensors import Sensors
    from coperc.sim.world import World

    scn = _load(args.scenario)
    seed = args.seed if args.seed is not None else scn.seed + SPLIT_SEED_OFFSET[args.split]
    scn = dataclasses.replace(scn, seed=seed)
    folder = f"{scn.name}_seed{seed}"
    total = args.frames * args.stride
    world, sensors = World(scn), Sensors(scn)
    try:
        write_protocol(args.out, args.split, folder, scn)
        for frame in progress(world.frames(total), total, f"{folder} {args.split}"):
            if frame.index % args.stride:
                continue
            write_frame(args.out, args.split, folder, frame, sensors.observe(frame), scn.comm.range_m)
    finally:
        world.close()
    print(f"wrote {args.frames} frames x {scn.cavs.count} CAVs to {Path(args.out) / args.split / folder}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    """Render one frame: every camera of every CAV, its BEV ground truth, the world from above."""
    from coperc.eval.pictures import frame_picture, save_png
    from coperc.sim.sensors import Sensors
    from coperc.sim.world import World

    scn = _load(args.scenario)
    world = World(scn)
    try:
        for frame in world.frames(args.frame + 1):
            pass
    finally:
        world.close()
    observations = Sensors(scn).observe(frame)
    path = save_png(args.out, frame_picture(frame, observations))
    print(f"wrote {path} (frame {frame.index}, {len(frame.cav_ids)} CAVs, {frame.appearance.lighting})")
    return 0


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="coperc",
        description="V2V collaborative perception: highway-env traffic, per-vehicle cameras, "
                    "BEV segmentation and fusion.",
        epilog="Run `coperc COMMAND --help` for the options of one command.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("validate", help="check scenario files and report the first problem in each",
                       description="Check scenario YAML files against the schema. A problem is "
                                   "reported as FILE: KEY.PATH: what was expected; exit code 2.")
    p.add_argument("files", nargs="+", metavar="SCENARIO", help="scenario YAML files")
    p.set_defaults(run=cmd_validate)

    p = sub.add_parser("dataset", help="simulate a scenario and write an OPV2V-layout dataset",
                       description="Simulate SCENARIO and write camera images, poses and BEV "
                                   "ground truth in the OPV2V camera-track layout: "
                                   "OUT/SPLIT/<scenario>_seed<S>/<cav_id>/<timestamp>.yaml ...")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--frames", type=_positive, default=100, help="frames to write (default 100)")
    p.add_argument("--out", required=True, help="dataset root folder")
    p.add_argument("--split", choices=sorted(SPLIT_SEED_OFFSET), default="train",
                   help="split folder (default train)")
    p.add_argument("--seed", type=_non_negative, default=None,
                   help="traffic and appearance seed (default: the scenario's seed, +1000 for "
                        "validate, +2000 for test, so splits never share traffic)")
    p.add_argument("--stride", type=_positive, default=1,
                   help="keep every STRIDE-th simulated frame (default 1)")
    p.set_defaults(run=cmd_dataset)

    p = sub.add_parser("show", help="draw one frame: all cameras, BEV ground truth, world from above",
                       description="Simulate SCENARIO up to FRAME and write a PNG with every camera "
                                   "of every CAV beside its BEV ground truth (vehicles the CAV "
                                   "does not see are darker), and the world from above.")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--frame", type=_non_negative, default=30, help="frame index (default 30)")
    p.add_argument("--out", default="show.png", help="PNG file to write (default show.png)")
    p.set_defaults(run=cmd_show)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `coperc` console script."""
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except UserError as exc:
        print(f"coperc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("coperc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
