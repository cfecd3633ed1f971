"""Vehicle agent: one CAV slot, which renders its cameras and runs its own TVB on every frame.

It publishes one payload per bandwidth level of the sweep, plus a report of what it sent.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter

from coperc.comm import keys
from coperc.comm.bus_errors import BusError
from coperc.config import load_scenario
from coperc.models.checkpoint import CheckpointError, load
from coperc.runtime import protocol
from coperc.runtime.run import checkpoint_of
from coperc.runtime.vehicle import VehicleNode
from coperc.sim.state import StateError, decode_frame


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coperc agent vehicle", description=__doc__.splitlines()[0])
    protocol.add_common_arguments(parser)
    parser.add_argument("--slot", type=int, required=True, help="which CAV of the scenario (0 = the first)")
    parser.add_argument("--checkpoint", default=None,
                        help="TVB checkpoint this vehicle runs (default: the scenario's, else the shipped weights)")
    return parser


def in_window(index: int, done: int, frames: int) -> bool:
    """Whether world frame `index` is one this vehicle can take next: after `done` (the newest it
    has finished), at most FRAME_WINDOW frames on, and one of the run's `frames`."""
    return done < index <= min(done + protocol.FRAME_WINDOW, frames - 1)


def _ended(items: list, frames: int, done: int, dropped: Counter) -> bool:
    """Whether one of the messages on the end key is the world's plausible end signal; count the rest."""
    ended = False
    for item in items:
        try:
            protocol.parse_end(item.payload, frames=frames, done=done)
            ended = True
        except protocol.ProtocolError as exc:
            dropped[exc.code] += 1
            print(f"vehicle: dropped an end signal ({exc.code}): {exc}", file=sys.stderr)
    return ended


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    protocol.lower_priority(protocol.VEHICLE_NICENESS)
    protocol.stop_on_signals()
    protocol.set_up_model_process(args.threads)
    scn = load_scenario(args.scenario)
    is_ego = args.every_ego or args.slot == scn.cavs.ego
    node = VehicleNode(scn, load(args.checkpoint or checkpoint_of(scn)), args.run, args.slot, send_own=is_ego,
                       send_levels=args.every_ego or not is_ego)
    with protocol.open_bus(args) as bus:
        frames = bus.subscribe(keys.world(args.run), maxsize=protocol.PIPELINE_DEPTH + 8, on_full="drop_newest")
        ended = bus.subscribe(keys.end(args.run), maxsize=4)
        bus.declare_liveliness("vehicle", args.slot)
        report_key = keys.vehicle_report(args.run, args.slot)
        done, dropped = -1, Counter()
        while done < args.frames - 1:
            item = frames.get(timeout=1.0)
            if item is None:
                if _ended(ended.drain(), args.frames, done, dropped) or ("world", "0") not in bus.alive_agents("world"):
                    break
                continue
            try:
                frame = decode_frame(item.payload)
            except StateError as exc:
                dropped["world_state"] += 1
                print(f"vehicle {args.slot}: dropped a world message: {exc}", file=sys.stderr)
                continue
            if not in_window(frame.index, done, args.frames):
                dropped["frame_window"] += 1
                print(f"vehicle {args.slot}: dropped world frame {frame.index} (finished {done} of {args.frames})",
                      file=sys.stderr)
                continue
            out = node.step(frame)
            report = {"frame": frame.index, "slot": args.slot, "cav": None, "messages": 0,
                      "bad_world": dropped["world_state"] + dropped["frame_window"], "dropped": dict(dropped)}
            if out is not None:
                t0 = time.perf_counter()
                for kind, level, data in out.messages:
                    bus.put(keys.payload(args.run, out.cav_id, kind, level), data)
                out.timing_ms["bus_ms"] = 1e3 * (time.perf_counter() - t0)
                report.update(cav=out.cav_id, messages=len(out.messages), timing_ms=out.timing_ms)
            bus.put(report_key, protocol.dump(report))
            done = frame.index
        # Stay until the ego has finished: leaving now would look like a lost vehicle to it.
        deadline = time.monotonic() + protocol.FRAME_TIMEOUT_S
        while ("ego", "0") in bus.alive_agents("ego") and time.monotonic() < deadline:
            time.sleep(0.2)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (BusError, CheckpointError) as exc:
        print(f"vehicle: {exc}", file=sys.stderr)
        sys.exit(2)
    except protocol.Stopped as why:
        print(f"vehicle: stopped ({why})", file=sys.stderr)
        sys.exit(143)
