"""`coperc dataset` and `coperc show`: simulate a scenario and write what its CAVs see."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from coperc.cli.common import UserError, non_negative, positive, probability
from coperc.data.splits import SPLIT_SEED_OFFSET, split_seed

MAX_EPISODES = 1000   # the splits' default seeds are 1000 apart


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `dataset` and `show` to the command line."""
    p = subparsers.add_parser("dataset", help="simulate a scenario and write an OPV2V-layout dataset",
                              description="Simulate SCENARIO and write camera images, poses and BEV "
                                          "ground truth in the OPV2V camera-track layout: "
                                          "OUT/SPLIT/<scenario>_seed<S>[_part<k>]/<cav_id>/<timestamp>.yaml ...; "
                                          "a new folder starts when the traffic resets or the set of CAVs changes")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--frames", type=positive, default=100, help="frames to write (default 100)")
    p.add_argument("--out", required=True, help="dataset root folder")
    p.add_argument("--split", choices=sorted(SPLIT_SEED_OFFSET), default="train",
                   help="split folder (default train)")
    p.add_argument("--seed", type=non_negative, default=None,
                   help="traffic and appearance seed (default: the scenario's seed +10000 for train, "
                        "+11000 for validate, +12000 for test, so that splits never share traffic with "
                        "each other or with `coperc run`, which simulates the scenario's own seed)")
    p.add_argument("--stride", type=positive, default=1,
                   help="keep every STRIDE-th simulated frame (default 1)")
    p.add_argument("--episodes", type=positive, default=1,
                   help=f"write EPISODES short episodes of FRAMES frames each, of seeds SEED, SEED+1, ...: "
                        f"many short episodes cover more traffic, lighting and rain than one long one "
                        f"(default 1, at most {MAX_EPISODES}, so that the splits' seeds never meet)")
    p.add_argument("--rain-probability", type=probability, default=None, metavar="P",
                   help="override the scenario's appearance.rain_probability, the chance that an episode "
                        "rains (for training data that sees rain more often than the scenario draws it)")
    p.add_argument("--aux-labels", action="store_true",
                   help="also write each camera's per-pixel depth (<ts>_depth<i>.png, uint16 mm) and class "
                        "(<ts>_labels<i>.png: 0 other, 1 road, 2 lane, 3 vehicle, 4 building), for image-space "
                        "supervision; OPV2V loaders ignore them")
    p.set_defaults(run=cmd_dataset)

    p = subparsers.add_parser("show", help="draw one frame: all cameras, BEV ground truth, world from above",
                              description="Simulate SCENARIO up to FRAME and write a PNG with every camera "
                                          "of every CAV beside its BEV ground truth (vehicles the CAV "
                                          "does not see are darker), and the world from above.")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--frame", type=non_negative, default=30, help="frame index (default 30)")
    p.add_argument("--out", default="show.png", help="PNG file to write (default show.png)")
    p.set_defaults(run=cmd_show)


def cmd_dataset(args: argparse.Namespace) -> int:
    """Simulate a scenario and write OPV2V camera-track folders, each with one fixed set of CAVs."""
    import dataclasses

    from coperc.config import load_scenario
    from coperc.data.record import record_split

    if args.episodes > MAX_EPISODES:
        raise UserError(f"--episodes: at most {MAX_EPISODES}, got {args.episodes}")
    scenario = load_scenario(args.scenario)
    if args.rain_probability is not None:
        scenario = dataclasses.replace(scenario, appearance=dataclasses.replace(
            scenario.appearance, rain_probability=args.rain_probability))
    first = split_seed(scenario.seed, args.split) if args.seed is None else args.seed
    for seed in range(first, first + args.episodes):
        recorded = record_split(scenario, args.out, args.split, args.frames, stride=args.stride,
                                seed=seed, aux_labels=args.aux_labels,
                                warn=lambda message: print(f"coperc: warning: {message}", file=sys.stderr))
        print(f"wrote {args.frames} frames to {len(recorded.folders)} scenario folder(s) of one fixed set of "
              f"CAVs each: {Path(args.out) / args.split / recorded.base}"
              + ("_part*" if len(recorded.folders) > 1 else ""))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    """Render one frame: every camera of every CAV, its BEV ground truth, the world from above."""
    from coperc.config import load_scenario
    from coperc.data.record import frame_at
    from coperc.eval.pictures import frame_picture, save_png

    frame, observations = frame_at(load_scenario(args.scenario), args.frame)
    path = save_png(args.out, frame_picture(frame, observations))
    print(f"wrote {path} (frame {frame.index}, {len(frame.cav_ids)} CAVs, {frame.appearance.lighting})")
    return 0
