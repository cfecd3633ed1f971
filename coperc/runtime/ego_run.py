"""One run seen from the ego: wait for each frame's messages, fuse and score them (`EgoNode`),
keep results.json current after every frame (so an interrupted run leaves its figures so far),
and write the report at the end."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coperc.comm import keys
from coperc.comm.bus import Bus
from coperc.comm.keys import OWN_LEVEL
from coperc.config import Scenario
from coperc.eval.evaluate import bev_panel
from coperc.eval.pictures import save_png
from coperc.eval.report import write_report
from coperc.eval.results import BusStats, Fault, FusionCost, LatencyStats, RunResults, WallClock
from coperc.models.checkpoint import Checkpoint
from coperc.runtime import protocol
from coperc.runtime.ego import EgoNode
from coperc.runtime.inbox import Inbox, expected
from coperc.runtime.run import build_run_strategies
from coperc.runtime.sweep import LinkSweep


@dataclass(frozen=True)
class EgoOptions:
    """How the ego of a run is asked to run it."""

    run_id: str
    frames: int
    out: Path                 # the run folder
    scenario_file: str        # the scenario file results.json and the report name
    checkpoint: str           # the TVB checkpoint they name
    every_ego: bool = False   # score every CAV as ego in turn
    pictures: int = 3         # frames drawn as BEV pictures


def picture_frames(frames: int, pictures: int) -> set[int]:
    """The frames drawn as pictures: `pictures` of them, evenly spread, neither the first nor the last."""
    if not pictures:
        return set()
    return set(np.linspace(0, frames - 1, pictures + 2)[1:-1].round().astype(int).tolist())


class EgoRun:
    """The ego's loop over the frames of a run."""

    def __init__(self, options: EgoOptions, scn: Scenario, checkpoint: Checkpoint, bus: Bus) -> None:
        self.options, self.scn, self.bus = options, scn, bus
        self.started, self.first_frame_time = time.time(), None
        self.sweep = LinkSweep.of(scn)
        self.node = EgoNode(scn, build_run_strategies(scn, checkpoint.model), self.sweep)
        self.slots, self.ego_slot = scn.cavs.count, scn.cavs.ego
        self.ego_slots = list(range(self.slots)) if options.every_ego else [self.ego_slot]
        self.out = options.out
        self.out.mkdir(parents=True, exist_ok=True)
        self.picture_frames = picture_frames(options.frames, options.pictures)
        self.pictures: list[str] = []
        self.faults: list[Fault] = []
        self.last_cav: dict[int, int] = {}  # slot -> the vehicle it drove last
        self.first_cavs: list[int] = []     # the CAVs' vehicle ids at the first frame
        self.inbox = Inbox(bus, options.run_id,
                           expected(scn, self.sweep, checkpoint.config, options.frames, self.ego_slots))
        self.ack = bus.publisher(keys.ack(options.run_id))

    def wait_for(self, index: int) -> str | None:
        """Pump the bus until frame `index` is complete; the reason it never will be, or None."""
        deadline = time.monotonic() + protocol.FRAME_TIMEOUT_S
        inbox = self.inbox
        while not inbox.complete(index, self.slots):
            if not inbox.pump():
                time.sleep(0.002)
            if (not self.options.every_ego and self.ego_slot in inbox.lost
                    and (index, self.ego_slot) not in inbox.report):
                return f"the ego's own vehicle agent (slot {self.ego_slot}) is gone; cannot go on"
            if time.monotonic() > deadline:
                return f"frame {index} incomplete after {protocol.FRAME_TIMEOUT_S:g} s"
        return None

    def note_lost_vehicles(self, index: int) -> None:
        """Record, once each, the vehicle agents whose liveliness went away before frame `index`."""
        for slot in sorted(self.inbox.lost):
            if not any(f.slot == slot for f in self.faults):
                self.faults.append(Fault(slot, self.last_cav.get(slot), index, "lost"))
                print(f"ego: vehicle agent {slot} is gone (liveliness) at frame {index}; going on without it",
                      file=sys.stderr)

    def score(self, index: int) -> None:
        """Fuse and score frame `index` for every ego slot (drawing it if it is a picture frame)."""
        inbox = self.inbox
        self.first_frame_time = self.first_frame_time or time.time()
        self.note_lost_vehicles(index)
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
                self.pictures.append(_picture(self.out, index, target, fused))
        inbox.forget(index)
        self.last_cav.update(enumerate(frame.cav_ids))

    def results(self, done: int, complete: bool, stopped: str | None = None) -> RunResults:
        """The run's results as of `done` finished frames."""
        scn, inbox, bus, options = self.scn, self.inbox, self.bus, self.options
        drops = inbox.drops()
        if bus.unauthenticated:
            drops["unauthenticated"] = bus.unauthenticated
        now = time.time()
        return RunResults(
            scenario=scn.name, scenario_file=options.scenario_file, seed=scn.seed, frames=options.frames,
            frames_done=done, complete=complete, stopped=stopped, frame_rate=scn.frame_rate,
            ego=self.first_cavs[self.ego_slot] if self.first_cavs else None, ego_slot=self.ego_slot,
            cavs=list(self.first_cavs), every_ego=options.every_ego, checkpoint=options.checkpoint,
            samples=scn.model.samples, payload=scn.fusion.payload,
            settings=[s.row() for s in self.sweep.settings], results=self.node.results(),
            bus=BusStats(messages=inbox.count, bytes=inbox.bytes, malformed=sum(drops.values()),
                         malformed_by_reason=dict(drops), authenticated=bus.secret is not None,
                         latency_ms=LatencyStats.of(inbox.latency_ms)),
            faults=list(self.faults), pictures=list(self.pictures),
            # per vehicle per frame, then the ego's per frame (all its egos in turn together)
            timing={**{k: v / max(inbox.timed_reports, 1) for k, v in inbox.timing.items()},
                    **{k: v / max(done, 1) for k, v in self.node.timing_ms.items()}},
            fusion_cost={s.name: FusionCost(ms=self.node.fuse_ms[s.name] / max(done, 1),
                                            calls=self.node.fuse_calls[s.name] / max(done, 1))
                         for s in self.node.strategies},
            wall_clock=WallClock(seconds=now - self.started,
                                 frames_per_s=done / max(now - (self.first_frame_time or self.started), 1e-9)),
        )

    def snapshot(self, done: int, complete: bool, stopped: str | None = None) -> RunResults:
        """`results`, written to results.json atomically (a reader never sees half of it)."""
        results = self.results(done, complete, stopped)
        results.write(self.out / "results.json")
        return results

    def run(self) -> int:
        """Every frame, then the report; 1 if the run cannot go on (results so far are kept)."""
        frames, run_id, bus = self.options.frames, self.options.run_id, self.bus
        try:
            for index in range(frames):
                failure = self.wait_for(index)
                if failure:
                    print(f"ego: {failure}", file=sys.stderr)
                    write_report(self.snapshot(index, complete=False, stopped=failure), self.out)
                    return 1
                self.score(index)
                self.snapshot(index + 1, complete=index + 1 == frames)
                self.ack.put(protocol.ack_message(index))
                bus.put(keys.progress(run_id), protocol.dump({"frame": index, "frames": frames}))
        except protocol.Stopped as why:
            # stopped from outside (coperc run interrupted, a closed terminal): keep what was scored
            write_report(self.snapshot(self.inbox.next_frame, complete=False, stopped=f"stopped by {why}"), self.out)
            raise
        self.inbox.take_ended()   # the world's end signal (its drop counts) went out with the last frame
        write_report(self.snapshot(frames, complete=True), self.out)
        bus.put(keys.progress(run_id), protocol.dump({"frame": frames, "frames": frames,
                                                      "report": str(self.out / "report.md")}))
        return 0


def _picture(out: Path, index: int, target: np.ndarray, fused: dict[str, dict[str, np.ndarray]]) -> str:
    """Ground truth and every strategy at unlimited bandwidth for one frame."""
    setting = "bw=inf" if "bw=inf" in fused else next(iter(fused))
    panels = [(f"{name} ({setting})", probs) for name, probs in fused[setting].items()]
    name = f"pictures/frame_{index:04d}.png"
    save_png(out / name, bev_panel(target.astype(np.float32), panels, None))
    return name
