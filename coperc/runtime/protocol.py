"""How the agents of one run talk: small JSON control messages, pacing, shared options.

Keys are built and parsed by coperc/comm/keys.py; array payloads use the binary wire format
(coperc/comm/wire.py); world frames use coperc/sim/state.py; everything else (a vehicle's
per-frame report, the ego's acknowledgements and progress) is small UTF-8 JSON defined here.
Nothing is unpickled.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from coperc.comm.auth import secret_from_env
from coperc.comm.bus import Bus
from coperc.comm.bus_config import BusConfig
from coperc.comm.wire import PayloadLimits
from coperc.errors import CopercError

if TYPE_CHECKING:
    from coperc.config import Scenario
    from coperc.models.config import ModelConfig

# The world runs at most this many frames ahead of the ego's last finished frame, so that a
# slow ego never has an unbounded backlog and every queue stays small.
PIPELINE_DEPTH = 2
# A message for a frame more than this far past the receiver's next frame cannot come from an
# agent of the run (the world is never more than PIPELINE_DEPTH frames ahead): it is dropped,
# so that nothing is buffered for frames that may never come.
FRAME_WINDOW = PIPELINE_DEPTH + 2
MAX_CONTROL_BYTES = 1 << 20
MAX_NAMES = 32              # drop reasons, timing stages: at most this many names in one message
EGO_ROLE, WORLD_ROLE = "ego", "world"   # who may send acks, who may send the end signal
STARTUP_TIMEOUT_S = 180.0   # agents import torch and load a checkpoint on 2 shared cores
FRAME_TIMEOUT_S = 120.0     # one frame of every agent, worst case


class ProtocolError(CopercError, ValueError):
    """A control message that is not the JSON object expected; `code` names the reason for the
    receiver's drop counts."""

    def __init__(self, detail: str, code: str = "control") -> None:
        super().__init__(detail)
        self.code = code


_NAME = re.compile(r"[a-z][a-z0-9_:]{0,47}")


def payload_limits(scenario: Scenario, model: ModelConfig) -> PayloadLimits:
    """The exact payload shapes of a run: maps on the scenario's grid, at most its samples of
    candidates, and (when it has feature-level strategies) the BEV features `model` encodes."""
    cells, grid = scenario.bev.cells, model.query_grid
    features = (model.embed_dim, grid.height, grid.width) if scenario.fusion.feature_level else None
    return PayloadLimits((cells, cells), scenario.model.samples, features)


def dump(doc: dict[str, Any]) -> bytes:
    """A control message."""
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


def load(data: bytes, required: tuple[str, ...], code: str = "control") -> dict[str, Any]:
    """Parse a control message holding at least `required` keys; anything else raises
    ProtocolError with `code` (never another exception, whatever the bytes)."""
    if len(data) > MAX_CONTROL_BYTES:
        raise ProtocolError(f"control message of {len(data)} bytes, cap {MAX_CONTROL_BYTES}", code)
    try:
        doc = json.loads(bytes(data))
    except RecursionError:
        raise ProtocolError("control message nests too deeply", code) from None
    except ValueError as err:  # JSONDecodeError, UnicodeDecodeError, an integer of > 4300 digits
        raise ProtocolError(f"control message is not JSON: {err}", code) from None
    if not isinstance(doc, dict) or any(k not in doc for k in required):
        raise ProtocolError(f"control message lacks {required}", code)
    return doc


def integer(doc: Mapping[str, Any], key: str, lo: int, hi: int, code: str) -> int:
    """doc[key] if it is an integer (not a bool) in [lo, hi], else ProtocolError(code)."""
    value = doc.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ProtocolError(f"'{key}' is {repr(value)[:40]}, expected an integer in [{lo}, {hi}]", code)
    return value


def counts(value: Any, code: str) -> dict[str, int]:
    """A {reason: count} map of drop counts: at most MAX_NAMES short lower-case names, counts >= 0."""
    if not isinstance(value, dict) or len(value) > MAX_NAMES or not all(
            isinstance(k, str) and _NAME.fullmatch(k) and isinstance(v, int) and not isinstance(v, bool)
            and 0 <= v < 1 << 53 for k, v in value.items()):
        raise ProtocolError(f"drop counts must map at most {MAX_NAMES} short names to counts", code)
    return dict(value)


def timings(value: Any, code: str) -> dict[str, float]:
    """A {stage: milliseconds} map: at most MAX_NAMES short lower-case names, finite values >= 0."""
    if not isinstance(value, dict) or len(value) > MAX_NAMES or not all(
            isinstance(k, str) and _NAME.fullmatch(k) and isinstance(v, (int, float)) and not isinstance(v, bool)
            and math.isfinite(v) and v >= 0 for k, v in value.items()):
        raise ProtocolError(f"timing_ms must map at most {MAX_NAMES} short names to finite ms >= 0", code)
    return {k: float(v) for k, v in value.items()}


# --- the control messages and their checks ---------------------------------------------------

def ack_message(frame: int) -> bytes:
    """The ego's acknowledgement of frame `frame`."""
    return dump({"frame": frame, "role": EGO_ROLE})


def parse_ack(data: bytes, *, acked: int, published: int) -> int:
    """The frame an acknowledgement is for, if it is plausible: sent as the ego, for a frame
    after `acked` (the newest acknowledged) and no later than `published` (the newest frame the
    world has put on the bus). ProtocolError codes: ack, ack_role, ack_frame."""
    doc = load(data, ("frame", "role"), "ack")
    if doc["role"] != EGO_ROLE:
        raise ProtocolError(f"ack from role {repr(doc['role'])[:40]}, only the {EGO_ROLE} acknowledges", "ack_role")
    return integer(doc, "frame", acked + 1, published, "ack_frame")


def end_message(frames: int, dropped: Mapping[str, int]) -> bytes:
    """The world's end signal: `frames` frames published, and what the world dropped, by reason."""
    return dump({"frames": frames, "role": WORLD_ROLE, "dropped": dict(dropped)})


def parse_end(data: bytes, *, frames: int, done: int) -> dict[str, int]:
    """The world's drop counts from an end signal, if it is plausible: sent as the world, for a run
    of `frames` frames, to a receiver whose newest frame `done` is within FRAME_WINDOW of the
    last. ProtocolError codes: end, end_role, end_frame."""
    doc = load(data, ("frames", "role"), "end")
    if doc["role"] != WORLD_ROLE:
        raise ProtocolError(f"end signal from role {repr(doc['role'])[:40]}, only the {WORLD_ROLE} ends a run",
                            "end_role")
    integer(doc, "frames", frames, frames, "end_frame")
    if done < frames - 1 - FRAME_WINDOW:
        raise ProtocolError(f"end signal at frame {done} of {frames}: too early to be the world's", "end_frame")
    return counts(doc.get("dropped", {}), "end")


def parse_progress(data: bytes, frames: int) -> int:
    """The frame count a progress message reports, 0 to `frames` (ProtocolError code progress)."""
    doc = load(data, ("frame",), "progress")
    if "frames" in doc:
        integer(doc, "frames", frames, frames, "progress")
    return integer(doc, "frame", 0, frames, "progress")


@dataclass(frozen=True)
class VehicleReport:
    """A vehicle's report of one finished frame, checked."""

    frame: int
    slot: int
    cav: int | None              # the vehicle it drove, None when the slot had none
    messages: int                # payload messages it published for the frame
    timing_ms: dict[str, float] | None
    dropped: dict[str, int]      # what the vehicle dropped so far, by reason


def parse_report(data: bytes, *, slots: int, first: int, last: int, max_messages: int) -> VehicleReport:
    """A vehicle report whose every field is of its type and range: slot < `slots`, frame in
    [first, last] (ProtocolError code frame_window) and at most `max_messages` messages;
    anything else raises ProtocolError code report."""
    doc = load(data, ("frame", "slot", "cav", "messages"), "report")
    slot = integer(doc, "slot", 0, slots - 1, "report")
    cav = None if doc["cav"] is None else integer(doc, "cav", 0, 0xFFFFFFFF, "report")
    messages = integer(doc, "messages", 0, max_messages, "report")
    timing = timings(doc["timing_ms"], "report") if "timing_ms" in doc else None
    dropped = counts(doc.get("dropped", {}), "report")
    frame = integer(doc, "frame", 0, 0xFFFFFFFF, "report")
    if not first <= frame <= last:
        raise ProtocolError(f"report for frame {frame}, expected {first} to {last}", "frame_window")
    return VehicleReport(frame, slot, cav, messages, timing, dropped)


# --- options every agent shares ---------------------------------------------------------------

def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Scenario, run id and bus endpoints: the same for every agent of a run."""
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file (the same for every agent)")
    parser.add_argument("--run", required=True, metavar="RUN_ID", help="run id shared by every agent of the run")
    parser.add_argument("--frames", type=int, required=True, help="frames the run lasts")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", metavar="ENDPOINT", help="listen here (the hub: e.g. tcp/127.0.0.1:7447)")
    where.add_argument("--connect", metavar="ENDPOINT", help="connect to the hub or a Zenoh router here")
    parser.add_argument("--client", action="store_true",
                        help="with --connect: join as a Zenoh client (of a router, e.g. `coperc router`) instead of a peer")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads of this process (default 1)")
    parser.add_argument("--every-ego", action="store_true",
                        help="evaluate every CAV as ego in turn (figures pooled over them); all agents must agree")


def open_bus(args: argparse.Namespace, **kwargs: Any) -> Bus:
    """The agent's bus: `bus_config(args)`, authenticated with the run secret in $COPERC_RUN_SECRET
    when it is set (`coperc run` sets it for its agents; by hand, set the same value on every machine)."""
    return Bus(bus_config(args), secret=secret_from_env(), **kwargs)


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


VEHICLE_NICENESS = 10
"""How much lower than the ego's the vehicles' CPU priority is. The ego fuses and scores every
frame in one thread, the one stage that cannot spread over the cores. At equal priority it got
a fifth of the machine while four vehicles were busy, and then the vehicles waited for it with a
core idle. At niceness 10 a vehicle weighs a tenth of the ego in Linux's scheduler, so the ego
runs whenever it has work and the vehicles fill the rest. Results do not depend on it: the links
run on simulated time."""


def lower_priority(niceness: int) -> None:
    """Lower this process's CPU priority by `niceness`, as far as the OS lets it (best effort).

    On Linux a thread's nice value is its own (libraries start threads at import), so every
    thread is lowered; and where the kernel groups processes by session (autogroup, the default
    on desktops and many servers), nice values weigh only within a session, and every agent has
    its own, so the session's group is lowered too.
    """
    import os

    tasks, autogroup = Path("/proc/self/task"), Path("/proc/self/autogroup")
    if not tasks.is_dir():   # not Linux: the process-wide call
        os.nice(niceness)
        return
    for tid in tasks.iterdir():
        try:
            current = os.getpriority(os.PRIO_PROCESS, int(tid.name))
            os.setpriority(os.PRIO_PROCESS, int(tid.name), min(19, current + niceness))
        except (ProcessLookupError, PermissionError):   # a thread that ended meanwhile, or not ours to change
            continue
    try:
        current = int(autogroup.read_text().split("nice")[1])   # "/autogroup-25 nice 0"
        autogroup.write_text(str(min(19, current + niceness)))
    except (OSError, IndexError, ValueError):   # no autogroup here, or not allowed
        pass


class Stopped(Exception):
    """SIGTERM or SIGHUP arrived: the agent winds down as on Ctrl-C (`stop_on_signals`)."""


def stop_on_signals() -> None:
    """Turn SIGTERM and SIGHUP into `Stopped` (so `finally` blocks run and partial results are
    written), and ask the kernel to send SIGTERM when the parent dies (Linux), so an agent never
    outlives the `coperc run` that started it, however that ended (kill -9 included)."""
    import ctypes
    import os
    import signal

    def stop(signum: int, _frame: object) -> None:
        raise Stopped(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, stop)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, stop)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        parent = os.getppid()
        if libc.prctl(1, int(signal.SIGTERM), 0, 0, 0) == 0 and os.getppid() != parent:  # PR_SET_PDEATHSIG
            raise Stopped("parent already gone")
    except (OSError, AttributeError):   # not Linux: the parent's own handlers stop the agents
        pass
