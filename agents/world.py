"""World agent: steps the scenario's traffic in lockstep and publishes one world frame per step.

It is the hub of a local run (it listens; the others connect), waits until every vehicle and the
ego are alive and subscribed, then publishes frame after frame, never more than PIPELINE_DEPTH
frames ahead of the ego's last acknowledged frame.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter

from coperc.comm import keys
from coperc.comm.bus_errors import BusError
from coperc.config import load_scenario
from coperc.runtime import protocol
from coperc.sim.state import encode_frame
from coperc.sim.world import World


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coperc agent world", description=__doc__.splitlines()[0])
    protocol.add_common_arguments(parser)
    return parser


class Pacing:
    """The world's view of the ego's acknowledgements: only plausible ones count (from the ego,
    for a frame published and not yet acknowledged); the others are dropped and counted by reason."""

    def __init__(self) -> None:
        self.acked = -1        # newest frame the ego acknowledged
        self.published = -1    # newest frame put on the bus
        self.dropped: Counter = Counter()

    def on_ack(self, data: bytes) -> None:
        """Take one message from the ack key (called on a Zenoh thread: never raises)."""
        try:
            self.acked = protocol.parse_ack(data, acked=self.acked, published=self.published)
        except protocol.ProtocolError as exc:
            if not self.dropped[exc.code]:
                print(f"world: dropped an acknowledgement ({exc.code}): {exc}", file=sys.stderr)
            self.dropped[exc.code] += 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    protocol.stop_on_signals()
    scn = load_scenario(args.scenario)
    with protocol.open_bus(args) as bus:  # listen first: the others are dialling already
        world = World(scn)
        bus.declare_liveliness("world", 0)
        pacing = Pacing()
        bus.subscribe(keys.ack(args.run), lambda item: pacing.on_ack(item.payload))
        expected = {("vehicle", str(k)) for k in range(scn.cavs.count)} | {("ego", "0")}
        bus.wait_for_agents(expected, timeout=protocol.STARTUP_TIMEOUT_S)
        publisher = bus.publisher(keys.world(args.run))
        publisher.wait_for_subscribers(count=len(expected), timeout=protocol.STARTUP_TIMEOUT_S)
        for frame in world.frames(args.frames):
            deadline = time.monotonic() + protocol.FRAME_TIMEOUT_S
            while pacing.acked < frame.index - protocol.PIPELINE_DEPTH:
                if time.monotonic() > deadline:
                    print(f"world: no acknowledgement of frame {frame.index - protocol.PIPELINE_DEPTH} "
                          f"from the ego within {protocol.FRAME_TIMEOUT_S:g} s", file=sys.stderr)
                    return 1
                time.sleep(0.002)
            pacing.published = frame.index   # before the put: the ego may ack it at once
            publisher.put(encode_frame(frame))
        bus.put(keys.end(args.run), protocol.end_message(args.frames, pacing.dropped))
        # Stay on the bus until the ego is done, so late joiners still find the hub.
        while pacing.acked < args.frames - 1 and ("ego", "0") in bus.alive_agents("ego"):
            time.sleep(0.1)
    world.close()
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BusError as exc:
        print(f"world: {exc}", file=sys.stderr)
        sys.exit(2)
    except protocol.Stopped as why:
        print(f"world: stopped ({why})", file=sys.stderr)
        sys.exit(143)
