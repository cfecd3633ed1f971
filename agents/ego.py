"""Ego agent: receives every vehicle's payloads, fuses them with every strategy under every link
setting, scores against ground truth and writes the run folder (results.json, report, plots)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from coperc.comm.bus import Bus, BusError, keys
from coperc.comm.wire import WireError, decode_message
from coperc.config import load_scenario
from coperc.eval.evaluate import bev_panel
from coperc.eval.pictures import save_png
from coperc.eval.report import write_json, write_report
from coperc.models.checkpoint import CheckpointError, load
from coperc.runtime import protocol
from coperc.runtime.run import RunError, build_run_strategies, checkpoint_of
from coperc.runtime.ego import EgoNode
from coperc.runtime.vehicle import OWN_LEVEL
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


class Inbox:
    """Everything received so far, validated, indexed by frame."""

    def __init__(self, bus: Bus, run: str) -> None:
        self.run = run
        self.frames = bus.subscribe(keys.world(run), maxsize=64, on_full="drop_newest")
        self.payloads = bus.subscribe(keys.payload(run) + "/*", maxsize=8192, on_full="drop_newest")
        self.reports = bus.subscribe(keys.results(run, "vehicle") + "/*", maxsize=4096, on_full="drop_newest")
        self.world: dict[int, object] = {}
        self.messages: dict[tuple[int, int], dict[str, object]] = {}
        self.report: dict[tuple[int, int], dict] = {}
        self.malformed: Counter = Counter()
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

    def pump(self) -> bool:
        """Move whatever has arrived into the indexes; True if anything did."""
        got = False
        for item in self.frames.drain():
            got = True
            try:
                frame = decode_frame(item.payload)
                self.world[frame.index] = frame
            except StateError:
                self.malformed["world_state"] += 1
        for item in self.payloads.drain():
            got = True
            self.count += 1
            self.bytes += len(item.payload)
            try:
                cav, kind, level = protocol.parse_payload_key(item.key)
                msg = decode_message(item.payload, expected_run=self.run, max_body_bytes=MAX_BODY_BYTES)
                if msg.sender != cav or msg.kind.name.lower() != kind:
                    raise WireError("key_mismatch", f"{item.key} carries sender {msg.sender} kind {msg.kind.name}")
            except (WireError, protocol.ProtocolError) as exc:
                self.malformed[getattr(exc, "code", "bad_key")] += 1
                continue
            if item.latency_s is not None:
                self.latency_ms.append(1e3 * item.latency_s)
            self.messages.setdefault((msg.frame, cav), {})[f"{level}/{kind}"] = msg
        for item in self.reports.drain():
            got = True
            try:
                doc = protocol.load(item.payload, ("frame", "slot", "cav", "messages"))
            except protocol.ProtocolError:
                self.malformed["report"] += 1
                continue
            self.report[(int(doc["frame"]), int(doc["slot"]))] = doc
            if "timing_ms" in doc:
                self.timed_reports += 1
                for name, value in doc["timing_ms"].items():
                    self.timing[name] += float(value)
        return got

    def complete(self, index: int, slots: int) -> bool:
        """Whether frame `index` and every live slot's report and messages for it are here."""
        if index not in self.world:
            return False
        for slot in range(slots):
            doc = self.report.get((index, slot))
            if doc is None:
                if slot in self.lost:
                    continue  # gone before it finished this frame: go on without it
                return False
            if doc["cav"] is not None and len(self.messages.get((index, doc["cav"]), {})) < doc["messages"]:
                return False
        return True

    def forget(self, index: int) -> None:
        """Drop what frame `index` needed (the ego's node keeps in-flight messages itself)."""
        self.world.pop(index, None)
        for key in [k for k in self.messages if k[0] <= index]:
            del self.messages[key]
        for key in [k for k in self.report if k[0] <= index]:
            del self.report[key]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    protocol.set_up_model_process(args.threads)
    started = time.time()
    scn = load_scenario(args.scenario)
    if args.seed is not None:
        scn = dataclasses.replace(scn, seed=args.seed)
    checkpoint = load(args.checkpoint or checkpoint_of(scn))
    node = EgoNode(scn, build_run_strategies(scn, checkpoint.model), scn.seed)
    slots, ego_slot = scn.cavs.count, scn.cavs.ego
    ego_slots = list(range(slots)) if args.every_ego else [ego_slot]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    picture_frames = set(np.linspace(0, args.frames - 1, args.pictures + 2)[1:-1].round().astype(int).tolist()) \
        if args.pictures else set()
    pictures, faults, first_frame_time = [], [], None
    last_cav: dict[int, int] = {}  # slot -> the vehicle it drove last
    first_cavs: list[int] = []     # the CAVs' vehicle ids at the first frame
    with Bus(protocol.bus_config(args), max_message_bytes=MAX_BODY_BYTES + 4096) as bus:
        inbox = Inbox(bus, args.run)
        bus.declare_liveliness("ego", 0)
        ack = bus.publisher(protocol.ack_key(args.run))
        for index in range(args.frames):
            deadline = time.monotonic() + protocol.FRAME_TIMEOUT_S
            while not inbox.complete(index, slots):
                if not inbox.pump():
                    time.sleep(0.002)
                if not args.every_ego and ego_slot in inbox.lost and (index, ego_slot) not in inbox.report:
                    print(f"ego: the ego's own vehicle agent (slot {ego_slot}) is gone; cannot go on", file=sys.stderr)
                    return 1
                if time.monotonic() > deadline:
                    print(f"ego: frame {index} incomplete after {protocol.FRAME_TIMEOUT_S:g} s", file=sys.stderr)
                    return 1
            first_frame_time = first_frame_time or time.time()
            for slot in sorted(inbox.lost):
                if not any(f["slot"] == slot for f in faults):
                    faults.append({"slot": slot, "vehicle": last_cav.get(slot), "frame": index, "event": "lost"})
                    print(f"ego: vehicle agent {slot} is gone (liveliness) at frame {index}; going on without it",
                          file=sys.stderr)
            frame = inbox.world[index]
            first_cavs = first_cavs or list(frame.cav_ids)
            for slot in ego_slots:
                if (slot in inbox.lost and (index, slot) not in inbox.report) or slot >= len(frame.cav_ids):
                    continue  # an ego in turn whose agent is gone: the others go on
                ego_cav = frame.cav_ids[slot]
                own = inbox.messages[(index, ego_cav)]
                received = {cav: {k: m for k, m in levels.items() if not k.startswith(OWN_LEVEL)}
                            for (f, cav), levels in inbox.messages.items() if f == index and cav != ego_cav}
                own_features = own.get(f"{OWN_LEVEL}/features")
                target, fused = node.step(frame, ego_cav, own[f"{OWN_LEVEL}/candidates"].array,
                                          own[f"{OWN_LEVEL}/confidence"].array, received,
                                          None if own_features is None else own_features.array)
                if index in picture_frames and slot == ego_slot:
                    pictures.append(_picture(out, index, target, fused))
            inbox.forget(index)
            ack.put(protocol.dump({"frame": index}))
            bus.put(protocol.progress_key(args.run), protocol.dump({"frame": index, "frames": args.frames}))
            last_cav.update(enumerate(frame.cav_ids))
        seconds = time.time() - started
        results = {
            "scenario": scn.name, "scenario_file": str(args.scenario), "seed": scn.seed, "frames": args.frames,
            "frame_rate": scn.frame_rate, "ego": first_cavs[ego_slot], "ego_slot": ego_slot, "cavs": first_cavs,
            "every_ego": args.every_ego,
            "checkpoint": str(args.checkpoint or checkpoint_of(scn)), "samples": scn.model.samples, "payload": scn.fusion.payload,
            "settings": [s.as_dict() for s in node.settings], "results": node.results(),
            "bus": {"messages": inbox.count, "bytes": inbox.bytes, "malformed": sum(inbox.malformed.values()),
                    "malformed_by_reason": dict(inbox.malformed), "latency_ms": _stats(inbox.latency_ms)},
            "faults": faults, "pictures": pictures,
            # per vehicle per frame, then the ego's per frame (all its egos in turn together)
            "timing": {**{k: v / max(inbox.timed_reports, 1) for k, v in inbox.timing.items()},
                       **{k: v / max(args.frames, 1) for k, v in node.timing_ms.items()}},
            "wall_clock": {"seconds": seconds,
                           "frames_per_s": args.frames / max(time.time() - (first_frame_time or started), 1e-9)},
        }
        write_json(results, out / "results.json")
        write_report(results, out)
        bus.put(protocol.progress_key(args.run), protocol.dump({"frame": args.frames, "frames": args.frames,
                                                                "report": str(out / "report.md")}))
    return 0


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
