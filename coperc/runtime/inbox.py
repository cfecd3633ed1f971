"""What the ego of a run accepts, and everything it has received so far, checked and indexed.

A message is kept only when the run can use it: world frames, payloads and vehicle reports from
the next frame to process to FRAME_WINDOW frames past it, payloads on the run's own level/kind
keys with its exact shapes. Everything else is dropped and counted, by reason.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

from coperc.comm import keys
from coperc.comm.bus import Bus
from coperc.comm.keys import OWN_LEVEL, BadKey
from coperc.comm.wire import PayloadLimits, WireError, decode_message
from coperc.config import Scenario
from coperc.models.config import ModelConfig
from coperc.runtime import protocol
from coperc.runtime.sweep import LinkSweep
from coperc.sim.state import StateError, decode_frame

MAX_BODY_BYTES = 64 * 1024 * 1024


@dataclass(frozen=True)
class Expected:
    """What the ego of a run accepts, all derived from the scenario and the model."""

    frames: int                       # the run's frames: 0 to frames - 1
    slots: int                        # CAV slots, one vehicle agent each
    limits: PayloadLimits             # exact payload shapes
    keys: frozenset[str]              # "<level>/<kind>" of every payload a vehicle may send
    own_keys: tuple[str, ...]         # what an ego's own vehicle sends on the on-board level
    ego_slots: frozenset[int]         # slots scored as ego


def expected(scn: Scenario, sweep: LinkSweep, model_config: ModelConfig, frames: int,
             ego_slots: Iterable[int]) -> Expected:
    """The frames, slots, payload shapes and level/kind keys of a run of `scn` on `model_config`."""
    map_kind = "candidates" if scn.fusion.payload == "candidates" else "confidence"
    features = ("features",) if scn.fusion.feature_level else ()
    own = tuple(f"{OWN_LEVEL}/{k}" for k in ("candidates", "confidence", *features))
    levels = [f"{level.name}/{k}" for level in sweep.levels for k in (map_kind, *features)]
    return Expected(frames, scn.cavs.count, protocol.payload_limits(scn, model_config), frozenset(own + tuple(levels)),
                    own, frozenset(ego_slots))


class Inbox:
    """Everything received so far, validated, indexed by frame.

    Only what the run can use is kept: world frames, payloads and reports from the next frame to
    process to FRAME_WINDOW frames past it, payloads on the run's own level/kind keys with its
    exact shapes. Everything else is dropped and counted in `malformed`, by reason.
    """

    def __init__(self, bus: Bus, run: str, expect: Expected) -> None:
        self.run = run
        self.expect = expect
        self.next_frame = 0
        self.frames = bus.subscribe(keys.world(run), maxsize=64, on_full="drop_newest")
        self.payloads = bus.subscribe(keys.payload(run), maxsize=8192, on_full="drop_newest")
        self.reports = bus.subscribe(keys.vehicle_report(run), maxsize=4096, on_full="drop_newest")
        self.ended = bus.subscribe(keys.end(run), maxsize=16, on_full="drop_newest")
        self.world: dict[int, object] = {}
        self.messages: dict[tuple[int, int], dict[str, object]] = {}
        self.report: dict[tuple[int, int], protocol.VehicleReport] = {}
        self.malformed: Counter = Counter()
        self.vehicle_dropped: dict[int, dict[str, int]] = {}   # slot -> its newest report's drop counts
        self.world_dropped: dict[str, int] = {}                # from the world's end signal
        self.latency_ms: list[float] = []
        self.bytes = 0
        self.count = 0
        self.lost: dict[int, float] = {}          # slot -> monotonic time its liveliness went away
        self.timing: Counter = Counter()       # summed over the vehicle reports that carry timing
        self.timed_reports = 0
        bus.watch_liveliness(self._on_liveliness, role="vehicle")

    def _on_liveliness(self, event) -> None:
        if not event.alive and event.agent_id.isdigit():
            self.lost.setdefault(int(event.agent_id), event.time)

    def window(self) -> tuple[int, int]:
        """The first and last frame a message may be for now."""
        return self.next_frame, min(self.next_frame + protocol.FRAME_WINDOW, self.expect.frames - 1)

    def _in_window(self, frame: int) -> bool:
        first, last = self.window()
        return first <= frame <= last

    def pump(self) -> bool:
        """Move whatever has arrived into the indexes; True if anything did."""
        got = False
        for item in self.frames.drain():
            got = True
            self.take_world(item.payload)
        for item in self.payloads.drain():
            got = True
            self.take_payload(item)
        for item in self.reports.drain():
            got = True
            self.take_report(item.payload)
        self.take_ended()
        return got

    def take_ended(self) -> None:
        """Take the world's end signal if it has come."""
        for item in self.ended.drain():
            self.take_end(item.payload)

    def take_world(self, data: bytes) -> None:
        """Keep a world frame of the window; count anything else."""
        try:
            frame = decode_frame(data)
        except StateError:
            self.malformed["world_state"] += 1
            return
        if not self._in_window(frame.index):
            self.malformed["frame_window"] += 1
            return
        self.world[frame.index] = frame

    def take_payload(self, item) -> None:
        """Keep a payload message (a `Received`) of the run's keys, shapes and window; count anything else."""
        self.count += 1
        self.bytes += len(item.payload)
        try:
            cav, kind, level = keys.parse_payload(item.key)
            if f"{level}/{kind}" not in self.expect.keys:
                raise protocol.ProtocolError(f"{item.key}: no such level and kind in this run", "unknown_level")
            msg = decode_message(item.payload, expected_run=self.run, max_body_bytes=MAX_BODY_BYTES,
                                 limits=self.expect.limits)
            if msg.sender != cav or msg.kind.name.lower() != kind:
                raise WireError("key_mismatch", f"{item.key} carries sender {msg.sender} kind {msg.kind.name}")
            if not self._in_window(msg.frame):
                raise WireError("frame_window", f"{item.key}: frame {msg.frame}, window {self.window()}")
        except (WireError, protocol.ProtocolError, BadKey) as exc:
            self.malformed[exc.code] += 1
            return
        if item.latency_s is not None:
            self.latency_ms.append(1e3 * item.latency_s)
        self.messages.setdefault((msg.frame, cav), {})[f"{level}/{kind}"] = msg

    def take_report(self, data: bytes) -> None:
        """Keep a vehicle report whose fields all check; count anything else."""
        first, last = self.window()
        try:
            report = protocol.parse_report(data, slots=self.expect.slots, first=first, last=last,
                                           max_messages=len(self.expect.keys))
        except protocol.ProtocolError as exc:
            self.malformed[exc.code] += 1
            return
        self.report[(report.frame, report.slot)] = report
        self.vehicle_dropped[report.slot] = report.dropped
        if report.timing_ms is not None:
            self.timed_reports += 1
            for name, value in report.timing_ms.items():
                if name in self.timing or len(self.timing) < protocol.MAX_NAMES:
                    self.timing[name] += value

    def take_end(self, data: bytes) -> None:
        """Keep the drop counts of the world's end signal; count an implausible one."""
        try:
            self.world_dropped = protocol.parse_end(data, frames=self.expect.frames, done=self.next_frame - 1)
        except protocol.ProtocolError as exc:
            self.malformed[exc.code] += 1

    def drops(self) -> Counter:
        """Every message of the run dropped, by reason: the ego's, then its vehicles' ("vehicle:...")
        and the world's ("world:...")."""
        out = Counter(self.malformed)
        for dropped in self.vehicle_dropped.values():
            out.update({f"vehicle:{k}": v for k, v in dropped.items() if v})
        out.update({f"world:{k}": v for k, v in self.world_dropped.items() if v})
        return out

    def complete(self, index: int, slots: int) -> bool:
        """Whether frame `index` and every live slot's report and messages for it are here (for an
        ego's slot, its own on-board messages too)."""
        frame = self.world.get(index)
        if frame is None:
            return False
        for slot in range(slots):
            report = self.report.get((index, slot))
            if report is None:
                if slot in self.lost:
                    continue  # gone before it finished this frame: go on without it
                return False
            cav = frame.cav_ids[slot] if slot < len(frame.cav_ids) else None
            if cav is None:
                continue
            got = self.messages.get((index, cav), {})
            if len(got) < report.messages:
                return False
            if slot in self.expect.ego_slots and any(k not in got for k in self.expect.own_keys):
                return False
        return True

    def forget(self, index: int) -> None:
        """Drop what frame `index` needed (the ego's node keeps in-flight messages itself); the
        window moves on to the next frame."""
        self.next_frame = max(self.next_frame, index + 1)
        for key in [k for k in self.world if k <= index]:
            del self.world[key]
        for key in [k for k in self.messages if k[0] <= index]:
            del self.messages[key]
        for key in [k for k in self.report if k[0] <= index]:
            del self.report[key]

