"""World agent: steps the scenario's traffic in lockstep and publishes one world frame per step.

It is the hub of a local run (it listens; the others connect), waits until every vehicle and the
ego are alive and subscribed, then publishes frame after frame, never more than PIPELINE_DEPTH
frames ahead of the ego's last acknowledged frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from coperc.comm.bus import Bus, BusError, keys
from coperc.config import load_scenario
from coperc.runtime import protocol
from coperc.sim.state import encode_frame
from coperc.sim.world import World


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coperc agent world", description=__doc__.splitlines()[0])
    protocol.add_common_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    scn = load_scenario(args.scenario)
    if args.seed is not None:
        scn = dataclasses.replace(scn, seed=args.seed)
    with Bus(protocol.bus_config(args)) as bus:  # listen first: the others are dialling already
        world = World(scn)
        bus.declare_liveliness("world", 0)
        acked = {"frame": -1}

        def on_ack(item) -> None:
            acked["frame"] = max(acked["frame"], int(protocol.load(item.payload, ("frame",))["frame"]))

        bus.subscribe(protocol.ack_key(args.run), on_ack)
        expected = {("vehicle", str(k)) for k in range(scn.cavs.count)} | {("ego", "0")}
        bus.wait_for_agents(expected, timeout=protocol.STARTUP_TIMEOUT_S)
        publisher = bus.publisher(keys.world(args.run))
        publisher.wait_for_subscribers(count=len(expected), timeout=protocol.STARTUP_TIMEOUT_S)
        for frame in world.frames(args.frames):
            deadline = time.monotonic() + protocol.FRAME_TIMEOUT_S
            while acked["frame"] < frame.index - protocol.PIPELINE_DEPTH:
                if time.monotonic() > deadline:
                    print(f"world: no acknowledgement of frame {frame.index - protocol.PIPELINE_DEPTH} "
                          f"from the ego within {protocol.FRAME_TIMEOUT_S:g} s", file=sys.stderr)
                    return 1
                time.sleep(0.002)
            publisher.put(encode_frame(frame))
        bus.put(protocol.end_key(args.run), protocol.dump({"frames": args.frames}))
        # Stay on the bus until the ego is done, so late joiners still find the hub.
        while acked["frame"] < args.frames - 1 and ("ego", "0") in bus.alive_agents("ego"):
            time.sleep(0.1)
    world.close()
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BusError as exc:
        print(f"world: {exc}", file=sys.stderr)
        sys.exit(2)
