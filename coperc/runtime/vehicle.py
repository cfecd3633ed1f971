"""What one connected vehicle does each frame: render its cameras, run its TVB, encode payloads.

The vehicle computes once per frame and encodes once per bandwidth level of the sweep: for each
level the link budget picks the most faithful representation that fits (`comm.budget`), and
each level's message is published under its own key. When the scenario lists feature-level
strategies, the vehicle also sends its BEV features (TVB's encoder output) at every level, each
fitted to the whole budget: map-level and feature-level strategies are each scored as if they
had the link to themselves. The ego's own vehicle also sends its candidates, fused map (and
features) at full precision on the `own` level (the on-board link, outside the simulated channel).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from coperc.comm.budget import EncodingMemo, bytes_per_frame, choose_representation
from coperc.comm.codecs import CodecSpec, ValueCodec, encode
from coperc.comm.keys import OWN_LEVEL
from coperc.comm.wire import PayloadKind, encode_message
from coperc.config import Scenario
from coperc.models.checkpoint import Checkpoint
from coperc.runtime.sweep import LinkSweep
from coperc.sim.camera import CameraRig
from coperc.sim.render import Renderer
from coperc.sim.world import WorldFrame

_OWN_CODEC = CodecSpec(ValueCodec.FLOAT16)
_OWN_FEATURES_CODEC = CodecSpec(ValueCodec.FLOAT32)   # features have no [0, 1] range to keep float16 exact


@dataclass
class Outgoing:
    """The messages of one vehicle at one frame, and how long it took to make them."""

    frame: int
    cav_id: int
    messages: list[tuple[PayloadKind, str, bytes]] = field(default_factory=list)  # (kind, level, wire bytes)
    timing_ms: dict[str, float] = field(default_factory=dict)


class VehicleNode:
    """One CAV slot of a scenario: its camera rig, renderer and TVB model."""

    def __init__(self, scenario: Scenario, model: Checkpoint, run_id: str, slot: int, *, send_own: bool,
                 send_levels: bool) -> None:
        """`send_own`: this slot is (or may be) the ego, so it sends its exact outputs on the `own`
        level; `send_levels`: it is a peer of some ego, so it sends one payload per bandwidth level."""
        self.scenario, self.run_id, self.slot = scenario, run_id, slot
        self.send_own, self.send_levels = send_own, send_levels
        self.model = model.model.eval()
        self.rig = CameraRig.from_config(scenario.cameras)
        self.renderer = Renderer(self.rig, scenario.cameras.max_distance, scenario.seed)
        self.kind = PayloadKind.CANDIDATES if scenario.fusion.payload == "candidates" else PayloadKind.CONFIDENCE
        self.send_features = bool(scenario.fusion.feature_level)
        # a peer sending confidence maps sends no candidates: their sigmoid alone costs 3 ms a frame
        self.sends_candidates = send_own or (send_levels and self.kind == PayloadKind.CANDIDATES)
        self.sweep = LinkSweep.of(scenario)
        # (level name, bytes a frame's message may take at that level's bandwidth)
        self.budgets = [(level.name, bytes_per_frame(level.bandwidth_mbps, scenario.frame_rate))
                        for level in self.sweep.levels]
        self.samples = scenario.model.samples
        k = torch.from_numpy(self.rig.intrinsics).float()[None]
        self._geometry = {"intrinsics": k, "cam_to_ego": torch.from_numpy(self.rig.cam_to_vehicle).float()[None]}

    def cav_of(self, frame: WorldFrame) -> int | None:
        """The vehicle this slot drives at `frame` (None when the scenario has fewer CAVs now)."""
        return frame.cav_ids[self.slot] if self.slot < len(frame.cav_ids) else None

    @torch.inference_mode()
    def perceive(self, frame: WorldFrame, cav: int
                 ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, dict[str, float]]:
        """Candidate probabilities (N, 3, H, W), fused probabilities (3, H, W) and BEV features
        (C, h, w), float32, + timing. The candidates are None when this vehicle sends none."""
        t0 = time.perf_counter()
        views = self.renderer.render(frame, cav)
        t1 = time.perf_counter()
        images = torch.from_numpy(views.images).permute(0, 3, 1, 2).float().div_(255.0)[None]
        # Latent draws seeded by (scenario seed, frame, vehicle): a rerun gives the same candidates.
        generator = torch.Generator().manual_seed(self.sweep.latent_seed(frame.index, cav))
        features = self.model.encoder(images, self._geometry["intrinsics"], self._geometry["cam_to_ego"])
        out = self.model.decode(features, {}, samples=self.samples, generator=generator, uncertainty=False)
        candidates = torch.sigmoid(out["candidates"][0]).numpy() if self.sends_candidates else None
        fused = torch.sigmoid(out["fused"][0]).numpy()
        t2 = time.perf_counter()
        return candidates, fused, features[0].numpy(), {"render_ms": 1e3 * (t1 - t0), "model_ms": 1e3 * (t2 - t1)}

    def step(self, frame: WorldFrame) -> Outgoing | None:
        """Everything this vehicle publishes for `frame` (None if the slot has no vehicle now)."""
        cav = self.cav_of(frame)
        if cav is None:
            return None
        candidates, fused, features, timing = self.perceive(frame, cav)
        me = frame.vehicle(cav)
        header = dict(run=self.run_id, sender=cav, frame=frame.index, capture_time=frame.time,
                      pose=(me.x, me.y, me.yaw))
        out = Outgoing(frame.index, cav, timing_ms=timing)
        t0 = time.perf_counter()
        if self.send_own:
            own = [(PayloadKind.CANDIDATES, candidates, _OWN_CODEC), (PayloadKind.CONFIDENCE, fused, _OWN_CODEC)]
            if self.send_features:
                own.append((PayloadKind.FEATURES, features, _OWN_FEATURES_CODEC))
            for kind, array, codec in own:
                out.messages.append((kind, OWN_LEVEL, encode_message(
                    kind=kind, codec=codec, shape=array.shape, body=encode(array, codec), **header)))
        if self.send_levels:
            sent = [(self.kind, candidates if self.kind == PayloadKind.CANDIDATES else fused)]
            if self.send_features:
                sent.append((PayloadKind.FEATURES, features))
            # one memo per array: a representation that several levels try is encoded once
            memos = [EncodingMemo() for _ in sent]
            for level, budget in self.budgets:
                for (kind, array), memo in zip(sent, memos):
                    decision = choose_representation(array, kind, budget, memo=memo)
                    if decision.sent:
                        message = encode_message(kind=kind, codec=decision.codec, shape=decision.shape,
                                                 body=decision.body, **header)
                        out.messages.append((kind, level, message))
        out.timing_ms["encode_ms"] = 1e3 * (time.perf_counter() - t0)
        return out
