"""How the agents of one run talk: keys, small JSON control messages, pacing, shared options.

Array payloads use the binary wire format (coperc/comm/wire.py); world frames use
coperc/sim/state.py; everything else (a vehicle's per-frame report, the ego's acknowledgements
and progress) is small UTF-8 JSON defined here. Nothing is unpickled.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any

from coperc.comm.bus import BusConfig, keys
from coperc.comm.wire import PayloadKind

# The world runs at most this many frames ahead of the ego's last finished frame, so that a
# slow ego never has an unbounded backlog and every queue stays small.
PIPELINE_DEPTH = 2
MAX_CONTROL_BYTES = 1 << 20
STARTUP_TIMEOUT_S = 180.0   # agents import torch and load a checkpoint on 2 shared cores
FRAME_TIMEOUT_S = 120.0     # one frame of every agent, worst case


class ProtocolError(ValueError):
    """A control message that is not the JSON object expected."""


def payload_key(run_id: str, cav: int, kind: PayloadKind, level: str) -> str:
    """coperc/<run>/payload/<vehicle>/<kind>/<level>: one bandwidth level's message."""
    return f"{keys.payload(run_id, cav, kind)}/{level}"


def parse_payload_key(key: str) -> tuple[int, str, str]:
    """(vehicle id, kind name, level) of a payload key (ProtocolError if it is not one)."""
    parts = str(key).split("/")
    if len(parts) != 6 or parts[2] != "payload" or not parts[3].isdigit():
        raise ProtocolError(f"not a payload key: {key!r}")
    return int(parts[3]), parts[4], parts[5]


def vehicle_report_key(run_id: str, slot: int) -> str:
    """Where vehicle slot `slot` reports each finished frame."""
    return keys.results(run_id, "vehicle", slot)


def ack_key(run_id: str) -> str:
    """Where the ego acknowledges each finished frame (the world paces itself on it)."""
    return keys.control(run_id, "ack")


def end_key(run_id: str) -> str:
    """Where the world says the last frame has been published."""
    return keys.control(run_id, "end")


def progress_key(run_id: str) -> str:
    """Where the ego reports progress and, at the end, where the report is."""
    return keys.results(run_id, "progress")


def dump(doc: dict[str, Any]) -> bytes:
    """A control message."""
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


def load(data: bytes, required: tuple[str, ...]) -> dict[str, Any]:
    """Parse a control message holding at least `required` keys."""
    if len(data) > MAX_CONTROL_BYTES:
        raise ProtocolError(f"control message of {len(data)} bytes, cap {MAX_CONTROL_BYTES}")
    try:
        doc = json.loads(bytes(data))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ProtocolError(f"control message is not JSON: {err}") from None
    if not isinstance(doc, dict) or any(k not in doc for k in required):
        raise ProtocolError(f"control message lacks {required}")
    return doc


# --- options every agent shares ---------------------------------------------------------------

def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Scenario, run id and bus endpoints: the same for every agent of a run."""
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file (the same for every agent)")
    parser.add_argument("--run", required=True, metavar="RUN_ID", help="run id shared by every agent of the run")
    parser.add_argument("--frames", type=int, required=True, help="frames the run lasts")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", metavar="ENDPOINT", help="listen here (the hub: e.g. tcp/127.0.0.1:7447)")
    where.add_argument("--connect", metavar="ENDPOINT", help="connect to the hub or a Zenoh router here")
    parser.add_argument("--client", action="store_true",
                        help="with --connect: join as a Zenoh client (of a zenohd router) instead of a peer")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads of this process (default 1)")
    parser.add_argument("--every-ego", action="store_true",
                        help="evaluate every CAV as ego in turn (figures pooled over them); all agents must agree")


def bus_config(args: argparse.Namespace) -> BusConfig:
    """The bus configuration the common arguments describe."""
    if args.listen:
        return BusConfig(run_id=args.run, listen=(args.listen,))
    # Agents start together, and the hub may take a while to listen on a loaded machine.
    if args.client:
        config = BusConfig.joining(args.run, args.connect, mode="client")
    else:
        config = BusConfig.member(args.run, args.connect)
    return dataclasses.replace(config, connect_timeout_s=STARTUP_TIMEOUT_S)


def set_up_model_process(threads: int) -> None:
    """Keep this process to `threads` CPU threads (several agents share a few cores) and keep the
    memory it frees for the next frame (`coperc.allocator`)."""
    import torch

    from coperc.allocator import keep_freed_memory

    torch.set_num_threads(max(1, threads))
    keep_freed_memory()
