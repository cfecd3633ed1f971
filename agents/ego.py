"""Ego agent: receives every vehicle's payloads, fuses them with every strategy under every link
setting, scores against ground truth and writes the run folder (results.json, report, plots)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coperc.comm.bus import Bus, BusError, keys
from coperc.comm.wire import PayloadLimits, WireError, decode_message
from coperc.config import Scenario, load_scenario
from coperc.eval.evaluate import bev_panel
from coperc.eval.pictures import save_png
from coperc.eval.report import write_json, write_report
from coperc.models.checkpoint import CheckpointError, load
from coperc.models.config import ModelConfig
from coperc.runtime import protocol
from coperc.runtime.run import RunError, build_run_strategies, checkpoint_of
from coperc.runtime.ego import EgoNode
from coperc.runtime.vehicle import OWN_LEVEL, bandwidth_levels, level_name
from coperc.sim.state import StateError, decode_frame

MAX_BODY_BYTES = 64 * 1024 * 1024


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coperc agent ego", description=__doc__.splitlines()[0])
    protocol.add_common_arguments(parser)
    parser.add_argument("--checkpoint", default=None,
                        help="TVB checkpoint whose BAF fuses across vehicles (default: the scenario's, else the shipped weights)")
    parser.add_argument("--out", required=True, help="run folder to write")
    parser.add_argument("--pictures", type=int, default=3, help="frames to draw as BEV pictures (default 3)")
    return parser


@dataclass(frozen=True)
class Expected:
    """What the ego of a run accepts, all derived from the scenario and the model."""

    frames: int                       # the run's frames: 0 to frames - 1
    slots: int                        # CAV slots, one vehicle agent each
    limits: PayloadLimits             # exact payload shapes
    keys: frozenset[str]              # "<level>/<kind>" of every payload a vehicle may send
    own_keys: tuple[str, ...]         # what an ego's own vehicle sends on the on-board level
    ego_slots: frozenset[int]         # slots scored as ego


def expected(scn: Scenario, model_config: ModelConfig, frames: int, ego_slots: Iterable[int]) -> Expected:
    """The frames, slots, payload shapes and level/kind keys of a run of `scn` on `model_config`."""
    map_kind = "candidates" if scn.fusion.payload == "candidates" else "confidence"
    features = ("features",) if scn.fusion.feature_level else ()
    own = tuple(f"{OWN_LEVEL}/{k}" for k in ("candidates", "confidence", *features))
    levels = [f"{level_name(i)}/{k}" for i in range(len(bandwidth_levels(scn))) for k in (map_kind, *features)]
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
        self.payloads = bus.subscribe(keys.payload(run) + "/*", maxsize=8192, on_full="drop_newest")
        self.reports = bus.subscribe(keys.results(run, "vehicle") + "/*", maxsize=4096, on_full="drop_newest")
        self.ended = bus.subscribe(protocol.end_key(run), maxsize=16, on_full="drop_newest")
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
            cav, kind, level = protocol.parse_payload_key(item.key)
            if f"{level}/{kind}" not in self.expect.keys:
                raise protocol.ProtocolError(f"{item.key}: no such level and kind in this run", "unknown_level")
            msg = decode_message(item.payload, expected_run=self.run, max_body_bytes=MAX_BODY_BYTES,
                                 limits=self.expect.limits)
            if msg.sender != cav or msg.kind.name.lower() != kind:
                raise WireError("key_mismatch", f"{item.key} carries sender {msg.sender} kind {msg.kind.name}")
            if not self._in_window(msg.frame):
                raise WireError("frame_window", f"{item.key}: frame {msg.frame}, window {self.window()}")
        except (WireError, protocol.ProtocolError) as exc:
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


class EgoRun:
    """One run seen from the ego: wait for each frame's messages, fuse and score them, keep
    results.json current after every frame (so an interrupted run leaves its figures so far)."""

    def __init__(self, args: argparse.Namespace, scn, checkpoint, bus: Bus) -> None:
        self.args, self.scn, self.bus = args, scn, bus
        self.started, self.first_frame_time = time.time(), None
        self.node = EgoNode(scn, build_run_strategies(scn, checkpoint.model), scn.seed)
        self.slots, self.ego_slot = scn.cavs.count, scn.cavs.ego
        self.ego_slots = list(range(self.slots)) if args.every_ego else [self.ego_slot]
        self.checkpoint_path = str(args.checkpoint or checkpoint_of(scn))
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.picture_frames = set(np.linspace(0, args.frames - 1, args.pictures + 2)[1:-1].round().astype(int)
                                  .tolist()) if args.pictures else set()
        self.pictures: list[str] = []
        self.faults: list[dict] = []
        self.last_cav: dict[int, int] = {}  # slot -> the vehicle it drove last
        self.first_cavs: list[int] = []     # the CAVs' vehicle ids at the first frame
        self.inbox = Inbox(bus, args.run, expected(scn, checkpoint.config, args.frames, self.ego_slots))
        self.ack = bus.publisher(protocol.ack_key(args.run))

    def wait_for(self, index: int) -> str | None:
        """Pump the bus until frame `index` is complete; the reason it never will be, or None."""
        deadline = time.monotonic() + protocol.FRAME_TIMEOUT_S
        inbox = self.inbox
        while not inbox.complete(index, self.slots):
            if not inbox.pump():
                time.sleep(0.002)
            if not self.args.every_ego and self.ego_slot in inbox.lost and (index, self.ego_slot) not in inbox.report:
                return f"the ego's own vehicle agent (slot {self.ego_slot}) is gone; cannot go on"
            if time.monotonic() > deadline:
                return f"frame {index} incomplete after {protocol.FRAME_TIMEOUT_S:g} s"
        return None

    def score(self, index: int) -> None:
        """Fuse and score frame `index` for every ego slot; then acknowledge it."""
        inbox, out = self.inbox, self.out
        self.first_frame_time = self.first_frame_time or time.time()
        for slot in sorted(inbox.lost):
            if not any(f["slot"] == slot for f in self.faults):
                self.faults.append({"slot": slot, "vehicle": self.last_cav.get(slot), "frame": index, "event": "lost"})
                print(f"ego: vehicle agent {slot} is gone (liveliness) at frame {index}; going on without it",
                      file=sys.stderr)
        frame = inbox.world[index]
        self.first_cavs = self.first_cavs or list(frame.cav_ids)
        for slot in self.ego_slots:
            if (slot in inbox.lost and (index, slot) not in inbox.report) or slot >= len(frame.cav_ids):
                continue  # an ego in turn whose agent is gone: the others go on
            ego_cav = frame.cav_ids[slot]
            own = inbox.messages[(index, ego_cav)]
            peers = set(frame.cav_ids[:self.slots]) - {ego_cav}   # only the run's CAVs send
            received = {cav: {k: m for k, m in levels.items() if not k.startswith(OWN_LEVEL)}
                        for (f, cav), levels in inbox.messages.items() if f == index and cav in peers}
            own_features = own.get(f"{OWN_LEVEL}/features")
            target, fused = self.node.step(frame, ego_cav, own[f"{OWN_LEVEL}/candidates"].array,
                                           own[f"{OWN_LEVEL}/confidence"].array, received,
                                           None if own_features is None else own_features.array)
            if index in self.picture_frames and slot == self.ego_slot:
                self.pictures.append(_picture(out, index, target, fused))
        inbox.forget(index)
        self.last_cav.update(enumerate(frame.cav_ids))

    def snapshot(self, done: int, complete: bool, stopped: str | None = None) -> dict:
        """results.json as of `done` finished frames, written atomically (a reader never sees half)."""
        args, scn, inbox, bus = self.args, self.scn, self.inbox, self.bus
        drops = inbox.drops()
        if bus.unauthenticated:
            drops["unauthenticated"] = bus.unauthenticated
        now = time.time()
        results = {
            "scenario": scn.name, "scenario_file": str(args.scenario), "seed": scn.seed, "frames": args.frames,
            "frames_done": done, "complete": complete, "stopped": stopped,
            "frame_rate": scn.frame_rate, "ego": self.first_cavs[self.ego_slot] if self.first_cavs else None,
            "ego_slot": self.ego_slot, "cavs": self.first_cavs, "every_ego": args.every_ego,
            "checkpoint": self.checkpoint_path, "samples": scn.model.samples, "payload": scn.fusion.payload,
            "settings": [s.as_dict() for s in self.node.settings], "results": self.node.results(),
            "bus": {"messages": inbox.count, "bytes": inbox.bytes, "malformed": sum(drops.values()),
                    "malformed_by_reason": dict(drops), "authenticated": bus.secret is not None,
                    "latency_ms": _stats(inbox.latency_ms)},
            "faults": self.faults, "pictures": self.pictures,
            # per vehicle per frame, then the ego's per frame (all its egos in turn together)
            "timing": {**{k: v / max(inbox.timed_reports, 1) for k, v in inbox.timing.items()},
                       **{k: v / max(done, 1) for k, v in self.node.timing_ms.items()}},
            "wall_clock": {"seconds": now - self.started,
                           "frames_per_s": done / max(now - (self.first_frame_time or self.started), 1e-9)},
        }
        write_json(results, self.out / "results.json")
        return results

    def run(self) -> int:
        """Every frame, then the report; 1 if the run cannot go on (results so far are kept)."""
        args, bus = self.args, self.bus
        try:
            for index in range(args.frames):
                failure = self.wait_for(index)
                if failure:
                    print(f"ego: {failure}", file=sys.stderr)
                    write_report(self.snapshot(index, complete=False, stopped=failure), self.out)
                    return 1
                self.score(index)
                self.snapshot(index + 1, complete=index + 1 == args.frames)
                self.ack.put(protocol.ack_message(index))
                bus.put(protocol.progress_key(args.run), protocol.dump({"frame": index, "frames": args.frames}))
        except protocol.Stopped as why:
            # stopped from outside (coperc run interrupted, a closed terminal): keep what was scored
            write_report(self.snapshot(self.inbox.next_frame, complete=False, stopped=f"stopped by {why}"), self.out)
            raise
        self.inbox.take_ended()   # the world's end signal (its drop counts) went out with the last frame
        write_report(self.snapshot(args.frames, complete=True), self.out)
        bus.put(protocol.progress_key(args.run), protocol.dump({"frame": args.frames, "frames": args.frames,
                                                                "report": str(self.out / "report.md")}))
        return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    protocol.stop_on_signals()
    protocol.set_up_model_process(args.threads)
    scn = load_scenario(args.scenario)
    if args.seed is not None:
        scn = dataclasses.replace(scn, seed=args.seed)
    checkpoint = load(args.checkpoint or checkpoint_of(scn))
    with protocol.open_bus(args, max_message_bytes=MAX_BODY_BYTES + 4096) as bus:
        ego = EgoRun(args, scn, checkpoint, bus)
        bus.declare_liveliness("ego", 0)
        return ego.run()


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "p50": None, "p95": None}
    v = np.asarray(values)
    return {"mean": float(v.mean()), "p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95))}


def _picture(out: Path, index: int, target: np.ndarray, fused: dict[str, dict[str, np.ndarray]]) -> str:
    """Ground truth and every strategy at unlimited bandwidth for one frame."""
    setting = "bw=inf" if "bw=inf" in fused else next(iter(fused))
    panels = [(f"{name} ({setting})", probs) for name, probs in fused[setting].items()]
    name = f"pictures/frame_{index:04d}.png"
    save_png(out / name, bev_panel(target.astype(np.float32), panels, None))
    return name


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (BusError, CheckpointError, RunError) as exc:
        print(f"ego: {exc}", file=sys.stderr)
        sys.exit(2)
    except protocol.Stopped as why:
        print(f"ego: stopped ({why}); partial results written", file=sys.stderr)
        sys.exit(143)
