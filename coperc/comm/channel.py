"""Simulated V2V links, in continuous simulated time, seeded and deterministic.

A message of n bytes sent at time t on a link arrives at

    t + queue wait + n * 8 / bandwidth + latency,   latency = fixed + U(0, jitter)

Jitter is uniform on [0, jitter] so the fixed latency is a floor (mean latency is fixed +
jitter / 2). A link sends one message at a time: a message sent while the previous one is still
being transmitted waits for it (FIFO), so a sender that exceeds the bandwidth sees its delay
grow, as it would on a real link; the budget module keeps messages within one frame's share.

Loss: with `burst_length` <= 1 each message is lost independently with probability `loss`
(whose mean loss burst is then 1 / (1 - loss)); above 1 it follows a two-state Gilbert-Elliott
chain (Good: every message arrives, Bad: every message is lost) with P(Bad -> Good) =
1 / burst_length and P(Good -> Bad) chosen so the stationary loss rate is `loss`. The chain
starts in its stationary distribution. Beyond `range_m` nothing arrives.

Every link (sender, receiver) draws from its own random stream, seeded by (seed, sender,
receiver), and draws the same numbers per message whatever the outcome: results depend only on
the seed and the calls made on that link, not on the order links are evaluated in, and two
configurations run with one seed see the same loss and jitter pattern.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

_LINK_STREAM, _POSE_STREAM = 0, 1


@dataclass(frozen=True)
class ChannelConfig:
    """One link setting; the scenario's comm section sweeps lists of these values."""

    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    bandwidth_mbps: float | None = None  # None: unlimited, no transmission time
    loss: float = 0.0
    burst_length: float = 1.0  # mean loss burst in messages; <= 1: independent losses
    range_m: float = 70.0
    pose_noise: bool = False
    sigma_xy_m: float = 0.2
    sigma_yaw_deg: float = 0.2

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"channel {f.name} = {v} must be finite")
        for name in ("latency_ms", "jitter_ms", "sigma_xy_m", "sigma_yaw_deg"):
            if getattr(self, name) < 0:
                raise ValueError(f"channel {name} = {getattr(self, name)} must be >= 0")
        if self.bandwidth_mbps is not None and self.bandwidth_mbps <= 0:
            raise ValueError(f"channel bandwidth_mbps = {self.bandwidth_mbps} must be > 0 (None: unlimited)")
        if not 0 <= self.loss <= 1:
            raise ValueError(f"channel loss = {self.loss} must be in [0, 1]")
        if self.range_m <= 0:
            raise ValueError(f"channel range_m = {self.range_m} must be > 0")
        if self.burst_length > 1 and self.loss > self.burst_length / (self.burst_length + 1):
            raise ValueError(f"channel loss = {self.loss} is unreachable with bursts of {self.burst_length} "
                             f"messages: at most {self.burst_length / (self.burst_length + 1):.3g}")


@dataclass(frozen=True)
class Delivery:
    """The fate of one message: `reason` is 'delivered', 'lost' or 'out_of_range'."""

    arrival_time: float | None
    lost: bool
    reason: str


@dataclass
class _Link:
    rng: np.random.Generator
    bad: bool | None = None  # Gilbert-Elliott state; None before the first message
    busy_until: float = field(default=-math.inf)


class Channel:
    """Every link of one channel setting; create one per setting with the run's seed."""

    def __init__(self, config: ChannelConfig, seed: int) -> None:
        self.config = config
        self.seed = int(seed)
        self._links: dict[tuple[int, int], _Link] = {}
        self._pose_rngs: dict[int, np.random.Generator] = {}
        if config.burst_length > 1:
            # Stationary P(Bad) = fail / (fail + recover) = loss; the config check keeps fail <= 1.
            self._recover = 1.0 / config.burst_length
            self._fail = config.loss * self._recover / (1.0 - config.loss)

    def _link(self, sender: int, receiver: int) -> _Link:
        key = (int(sender), int(receiver))
        if key not in self._links:
            if min(key) < 0:
                raise ValueError(f"link ids {key} must be non-negative")
            self._links[key] = _Link(np.random.default_rng([self.seed, _LINK_STREAM, *key]))
        return self._links[key]

    def _lost(self, link: _Link, u: float) -> bool:
        cfg = self.config
        if cfg.burst_length <= 1:
            return u < cfg.loss
        if link.bad is None:
            link.bad = u < cfg.loss
        elif link.bad:
            link.bad = u >= self._recover
        else:
            link.bad = u < self._fail
        return link.bad

    def transmit(self, sender: int, receiver: int, send_time: float, n_bytes: int,
                 distance: float) -> Delivery:
        """Send `n_bytes` (the whole message) at `send_time` (s) over `distance` (m).

        Calls on one link must come in send order (the queue and the loss chain are state).
        """
        if n_bytes < 0 or not math.isfinite(send_time) or not distance >= 0:
            raise ValueError(f"bad transmit: send_time {send_time}, n_bytes {n_bytes}, distance {distance}")
        cfg = self.config
        link = self._link(sender, receiver)
        u_loss, u_jitter = link.rng.random(2)
        start = max(send_time, link.busy_until)
        tx = 0.0 if cfg.bandwidth_mbps is None else n_bytes * 8 / (cfg.bandwidth_mbps * 1e6)
        link.busy_until = start + tx
        lost = self._lost(link, u_loss)
        if distance > cfg.range_m:
            return Delivery(None, True, "out_of_range")
        if lost:
            return Delivery(None, True, "lost")
        latency = (cfg.latency_ms + u_jitter * cfg.jitter_ms) / 1000.0
        return Delivery(start + tx + latency, False, "delivered")

    def noisy_pose(self, sender: int, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        """The pose `sender` attaches to a message: Gaussian noise on x, y (m) and yaw (rad) when on.

        Each call is a fresh draw from the sender's own stream.
        """
        x, y, yaw = (float(v) for v in pose)
        if not self.config.pose_noise:
            return x, y, yaw
        sender = int(sender)
        if sender not in self._pose_rngs:
            if sender < 0:
                raise ValueError(f"sender id {sender} must be non-negative")
            self._pose_rngs[sender] = np.random.default_rng([self.seed, _POSE_STREAM, sender])
        dx, dy, dyaw = self._pose_rngs[sender].normal(size=3)
        cfg = self.config
        return (x + dx * cfg.sigma_xy_m, y + dy * cfg.sigma_xy_m,
                yaw + dyaw * math.radians(cfg.sigma_yaw_deg))
