"""The ego's side of a run: simulated links, warping, every fusion strategy, and the scores.

Per frame the ego gets its own candidates and fused map (on-board, exact) and, from every peer,
one message per bandwidth level. For each link setting of the sweep it passes the peer's message
of that setting's level through that setting's `Channel` (latency, jitter, transmission time,
loss, range, pose noise: simulated time, seeded), then fuses at the frame's deadline with the
newest message of each peer that has arrived by then, warped from the sender's pose at capture
into the ego's pose now. A message that arrives after the next frame has started is late: it is
used at a later frame (misplaced, as on the road) or superseded.

With feature-level strategies in the scenario every peer sends two payloads per level, its map
(`fusion.payload`) and its BEV features, and each kind travels its own copy of the setting's
channel, seeded alike: the same messages are lost on both, and each arrives after its own
transmission time. Map-level strategies fuse what arrived of the maps, feature-level ones what
arrived of the features.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import torch

from coperc.comm.channel import Channel, ChannelConfig
from coperc.comm.wire import Message
from coperc.config import FEATURE_LEVEL, Scenario
from coperc.eval.evaluate import finite_or_none
from coperc.eval.metrics import IoUAccumulator
from coperc.eval.results import ResultRow
from coperc.fusion import AgentFeatures, AgentMaps, FusionInput, FusionStrategy
from coperc.geometry import BevGrid, invert, pose_matrix
from coperc.models.config import NUM_CLASSES
from coperc.runtime.sweep import LinkSetting, LinkSweep
from coperc.sim.bev import CLASS_NAMES, bev_ground_truth
from coperc.sim.world import WorldFrame

MAX_AGE_S = 1.0  # older messages are not fused: a second-old map is more wrong than useful


class _SamePayloads:
    """Names the payloads of one frame by content: two arrays of one group (a sender's payload
    kind at one capture time) get the same name exactly when their shapes, dtypes and bits are
    equal. Comparing bits with the few others of a group costs less than hashing every array.
    """

    def __init__(self) -> None:
        self._seen: dict[tuple, list[np.ndarray]] = {}

    def name(self, group: tuple, array: np.ndarray) -> tuple:
        """A hashable name of `array` within `group`."""
        bits = np.ascontiguousarray(array).reshape(-1).view(f"u{array.itemsize}")
        kind = (array.shape, array.dtype.str)
        seen = self._seen.setdefault((group, kind), [])
        for number, other in enumerate(seen):
            if np.array_equal(other, bits):
                return kind, number
        seen.append(bits)
        return kind, len(seen) - 1


@dataclass
class _InFlight:
    """A peer's message as it travels one setting's link."""

    arrival: float
    message: Message
    pose: tuple[float, float, float]   # the pose it carries, after the link's pose noise


@dataclass
class _LinkStats:
    sent: int = 0
    not_sent: int = 0
    delivered: int = 0
    late: int = 0
    lost: int = 0
    out_of_range: int = 0
    wire_bytes: int = 0
    codecs: Counter = field(default_factory=Counter)


class EgoNode:
    """Fuses and scores every strategy under every link setting, frame after frame."""

    def __init__(self, scenario: Scenario, strategies: list[FusionStrategy], sweep: LinkSweep) -> None:
        self.scenario = scenario
        self.strategies = strategies
        self.grid = BevGrid(scenario.bev.cells, scenario.bev.cells, scenario.bev.resolution)
        self.sweep = sweep
        self.settings = sweep.settings
        self.dt = 1.0 / scenario.frame_rate
        comm = scenario.comm
        self.map_kind = scenario.fusion.payload
        self.kinds = [self.map_kind] + (["features"] if any(f.name in FEATURE_LEVEL for f in strategies) else [])
        links = [(s.id, kind) for s in self.settings for kind in self.kinds]
        setting_of = {s.id: s for s in self.settings}
        self.channels = {(sid, kind): Channel(ChannelConfig(
            latency_ms=setting_of[sid].latency_ms, jitter_ms=comm.jitter_ms,
            bandwidth_mbps=setting_of[sid].bandwidth_mbps, loss=setting_of[sid].loss,
            burst_length=comm.burst_length, range_m=comm.range_m, pose_noise=comm.pose_noise.enabled,
            sigma_xy_m=comm.pose_noise.sigma_xy_m, sigma_yaw_deg=comm.pose_noise.sigma_yaw_deg), sweep.seed)
            for sid, kind in links}
        # per (setting, payload kind), per link (receiver, sender): its messages in the air or newest arrived
        self.in_flight: dict[tuple[str, str], dict[tuple[int, int], list[_InFlight]]] = {k: {} for k in links}
        self.scores = {(s.id, f.name): IoUAccumulator(NUM_CLASSES) for s in self.settings for f in strategies}
        self.links = {k: _LinkStats() for k in links}
        self.timing_ms: Counter = Counter()
        self.fuse_ms: Counter = Counter()      # per strategy: its part of timing_ms["fuse_ms"]
        self.fuse_calls: Counter = Counter()

    @torch.inference_mode()
    def step(self, frame: WorldFrame, ego_cav: int, own_candidates: np.ndarray, own_fused: np.ndarray,
             received: dict[int, dict[str, Message]], own_features: np.ndarray | None = None
             ) -> tuple[np.ndarray, dict[str, dict[str, np.ndarray]]]:
        """Fuse and score one frame as seen by `ego_cav`.

        Returns the ego's ground truth (3, H, W) bool and the fused probabilities per setting id
        and strategy name.

        received: peer vehicle id -> "<level name>/<payload kind>" -> its message captured at
        this frame. own_features: the ego's BEV features (C, h, w), needed by feature-level
        strategies. Calling this for several egos of one frame (every CAV as ego in turn) scores
        them all into the same figures: each ego has its own links.
        """
        t0 = time.perf_counter()
        ego = frame.vehicle(ego_cav)
        ego_pose = ego.pose()
        target = bev_ground_truth(frame.road, [v for v in frame.vehicles if v.vehicle_id != ego_cav],
                                  ego_pose, self.grid)
        own = []
        if "features" in self.kinds:
            if own_features is None:
                raise ValueError("feature-level strategies need the ego's own BEV features")
            own = [AgentFeatures(torch.from_numpy(own_features), torch.eye(4))]
        inputs_base = dict(ego=torch.from_numpy(own_candidates), ego_fused=torch.from_numpy(own_fused),
                           seed=self.sweep.latent_seed(frame.index, ego_cav))
        deadline = frame.time + self.dt
        world_to_ego = invert(ego_pose)
        placed: dict[tuple, AgentMaps | AgentFeatures] = {}
        same = _SamePayloads()
        names: dict[int, tuple] = {}   # id(message) -> its name by content: each message is compared once
        out: dict[str, dict[str, np.ndarray]] = {}
        fused_by_inputs: dict[tuple, np.ndarray] = {}
        counts_by_inputs: dict[tuple, np.ndarray] = {}   # every accumulator has the same threshold
        fuse_s = 0.0
        for setting in self.settings:
            arrived_by_kind: dict[str, list] = {}
            used: dict[str, list] = {kind: [] for kind in self.kinds}
            for kind in self.kinds:
                self._transmit(setting, kind, frame, ego_cav, ego, received)
                arrived_by_kind[kind] = []
                for sender, newest in self._newest_arrived(setting, kind, ego_cav, frame.time, deadline):
                    # Keyed by content: lossless codecs at several levels (float32, float32+zstd)
                    # decode to the same array, and those settings then fuse once.
                    msg = newest.message
                    if id(msg) not in names:
                        names[id(msg)] = same.name((kind, sender, msg.capture_time), msg.array)
                    key = (kind, sender, msg.capture_time, newest.pose, names[id(msg)])
                    if key not in placed:
                        array, pose = torch.from_numpy(newest.message.array), pose_matrix(*newest.pose)
                        placed[key] = (AgentFeatures(array, world_to_ego @ pose) if kind == "features"
                                       else AgentMaps.from_message(array, pose, ego_pose, self.grid))
                    arrived_by_kind[kind].append(placed[key])
                    used[kind].append(key)
            t1 = time.perf_counter()
            inputs = FusionInput(agents=arrived_by_kind[self.map_kind],
                                 features=own + arrived_by_kind.get("features", []), **inputs_base)
            out[setting.id] = {}
            for strategy in self.strategies:
                # Settings that deliver a strategy the same payloads (e.g. every lossless, on-time
                # link) fuse it once, and score it once; a strategy depends on its own payload kind only.
                signature = (strategy.name, tuple(sorted(used[self._payload_of(strategy)])))
                if signature not in fused_by_inputs:
                    started = time.perf_counter()
                    fused_by_inputs[signature] = strategy.fuse(inputs).numpy()
                    self.fuse_ms[strategy.name] += 1e3 * (time.perf_counter() - started)
                    self.fuse_calls[strategy.name] += 1
                out[setting.id][strategy.name] = fused_by_inputs[signature]
                score = self.scores[(setting.id, strategy.name)]
                if signature not in counts_by_inputs:
                    counts_by_inputs[signature] = score.measure(fused_by_inputs[signature], target)
                score.add_counts(counts_by_inputs[signature])
            fuse_s += time.perf_counter() - t1
        self.timing_ms["fuse_ms"] += 1e3 * fuse_s
        self.timing_ms["score_ms"] += 1e3 * (time.perf_counter() - t0 - fuse_s)
        return target, out

    def _payload_of(self, strategy: FusionStrategy) -> str:
        """The payload kind a strategy fuses: features for feature-level ones, else the map kind."""
        return "features" if strategy.name in FEATURE_LEVEL else self.map_kind

    def _newest_arrived(self, setting: LinkSetting, kind: str, ego_cav: int, now: float, deadline: float):
        """(sender, its newest message arrived by `deadline`) for every peer of `ego_cav` with one
        young enough to fuse; older arrivals are forgotten, those still in the air kept."""
        links = self.in_flight[(setting.id, kind)]
        for (receiver, sender), flights in sorted(links.items()):
            if receiver != ego_cav:
                continue
            arrived = [f for f in flights if f.arrival < deadline]
            if not arrived:
                continue
            newest = max(arrived, key=lambda f: f.message.capture_time)
            links[(receiver, sender)] = [f for f in flights if f.arrival >= deadline or f is newest]
            if now - newest.message.capture_time <= MAX_AGE_S:
                yield sender, newest

    def _transmit(self, setting: LinkSetting, kind: str, frame: WorldFrame, ego_cav: int, ego, received) -> None:
        channel, stats = self.channels[(setting.id, kind)], self.links[(setting.id, kind)]
        for sender in sorted(received):
            msg = received[sender].get(f"{setting.level}/{kind}")
            if msg is None:
                stats.not_sent += 1
                continue
            distance = math.hypot(msg.pose[0] - ego.x, msg.pose[1] - ego.y)
            delivery = channel.transmit(sender, ego_cav, msg.capture_time, msg.wire_bytes, distance)
            stats.sent += 1
            stats.wire_bytes += msg.wire_bytes
            stats.codecs[str(msg.codec)] += 1
            if delivery.reason == "out_of_range":
                stats.out_of_range += 1
                continue
            if delivery.lost:
                stats.lost += 1
                continue
            stats.delivered += 1
            if delivery.arrival_time >= msg.capture_time + self.dt:
                stats.late += 1
            pose = channel.noisy_pose(sender, msg.pose)
            self.in_flight[(setting.id, kind)].setdefault((ego_cav, sender), []).append(
                _InFlight(delivery.arrival_time, msg, pose))

    def results(self) -> list[ResultRow]:
        """One row per (setting, strategy), as results.json records them."""
        rows = []
        for setting in self.settings:
            for strategy in self.strategies:
                kind = self._payload_of(strategy)
                stats = self.links[(setting.id, kind)]
                acc = self.scores[(setting.id, strategy.name)]
                opv2v, cvt = acc.opv2v(), acc.cvt()
                sends = strategy.name != "ego"
                rows.append(ResultRow(
                    setting=setting.id, strategy=strategy.name, payload=kind if sends else None,
                    iou_opv2v={n: finite_or_none(v) for n, v in zip(CLASS_NAMES, opv2v)},
                    iou_cvt={n: finite_or_none(v) for n, v in zip(CLASS_NAMES, cvt)},
                    mean_iou=finite_or_none(np.nanmean(opv2v)) if np.isfinite(opv2v).any() else None,
                    bytes_per_frame=(stats.wire_bytes / stats.sent if stats.sent else 0.0) if sends else None,
                    codec=stats.codecs.most_common(1)[0][0] if sends and stats.codecs else None,
                    codecs=dict(stats.codecs) if sends else {},
                    delivered=stats.delivered, late=stats.late, lost=stats.lost,
                    out_of_range=stats.out_of_range, not_sent=stats.not_sent,
                ))
        return rows
