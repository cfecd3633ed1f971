"""Ego agent: receives every vehicle's payloads, fuses them with every strategy under every link
setting, scores against ground truth and writes the run folder (results.json, report, plots)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from coperc.comm.bus_errors import BusError
from coperc.config import load_scenario
from coperc.models.checkpoint import CheckpointError, load
from coperc.runtime import protocol
from coperc.runtime.ego_run import EgoOptions, EgoRun
from coperc.runtime.inbox import MAX_BODY_BYTES
from coperc.runtime.run import RunError, checkpoint_of


def build_parser() -> argparse.ArgumentParser:
    """The ego's options: the common ones, its checkpoint, the run folder and the pictures."""
    parser = argparse.ArgumentParser(prog="coperc agent ego", description=__doc__.splitlines()[0])
    protocol.add_common_arguments(parser)
    parser.add_argument("--checkpoint", default=None,
                        help="TVB checkpoint whose BAF fuses across vehicles (default: the scenario's, else the shipped weights)")
    parser.add_argument("--out", required=True, help="run folder to write")
    parser.add_argument("--pictures", type=int, default=3, help="frames to draw as BEV pictures (default 3)")
    parser.add_argument("--scenario-file", default=None, metavar="NAME",
                        help="the scenario file results.json and the report name (default: SCENARIO; `coperc run` "
                             "passes the file it was given, the agents read the resolved copy in the run folder)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ego of one run; 0 when every frame was scored and the report written."""
    args = build_parser().parse_args(argv)
    protocol.stop_on_signals()
    protocol.set_up_model_process(args.threads)
    scn = load_scenario(args.scenario)
    checkpoint_path = args.checkpoint or checkpoint_of(scn)
    checkpoint = load(checkpoint_path)
    options = EgoOptions(run_id=args.run, frames=args.frames, out=Path(args.out),
                         scenario_file=args.scenario_file or args.scenario, checkpoint=str(checkpoint_path),
                         every_ego=args.every_ego, pictures=args.pictures)
    with protocol.open_bus(args, max_message_bytes=MAX_BODY_BYTES + 4096) as bus:
        ego = EgoRun(options, scn, checkpoint, bus)
        bus.declare_liveliness("ego", 0)
        return ego.run()


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (BusError, CheckpointError, RunError) as exc:
        print(f"ego: {exc}", file=sys.stderr)
        sys.exit(2)
    except protocol.Stopped as why:
        print(f"ego: stopped ({why}); partial results written", file=sys.stderr)
        sys.exit(143)
