"""The link sweep of a run, computed once from its scenario and shared by every agent.

Its bandwidth levels are what each vehicle encodes a payload for (one message per level, under
the level's key part "L<index>"); its settings are the points the ego scores every strategy at:
every bandwidth at the first latency and loss, then every latency and every loss at unlimited
bandwidth (with the first value of the other); its seed seeds the simulated links and the latent
draws, so that a rerun gives the same figures.
"""

from __future__ import annotations

from dataclasses import dataclass

from coperc.comm.keys import level_name
from coperc.config import Scenario
from coperc.eval.results import SettingRow, Sweep


@dataclass(frozen=True)
class BandwidthLevel:
    """One distinct bandwidth of the sweep, and the key part its messages travel under."""

    name: str                       # "L3"
    bandwidth_mbps: float | None    # None: unlimited


@dataclass(frozen=True)
class LinkSetting:
    """One point of the sweep: a bandwidth level with one latency and one loss rate."""

    id: str
    sweep: Sweep
    bandwidth_mbps: float | None
    latency_ms: float
    loss: float
    level: str                      # the name of its bandwidth level: which message it carries

    def row(self) -> SettingRow:
        """The setting as results.json records it."""
        return SettingRow(self.id, self.sweep, self.bandwidth_mbps, self.latency_ms, self.loss)


@dataclass(frozen=True)
class LinkSweep:
    """The bandwidth levels and link settings of a run, and the seed of its random draws."""

    levels: tuple[BandwidthLevel, ...]
    settings: tuple[LinkSetting, ...]
    seed: int

    @classmethod
    def of(cls, scenario: Scenario) -> LinkSweep:
        """The sweep of `scenario`: its distinct bandwidths (and unlimited) in scenario order,
        and its settings."""
        comm = scenario.comm
        bandwidths: list[float | None] = list(dict.fromkeys((*comm.bandwidth_mbps, None)))
        levels = tuple(BandwidthLevel(level_name(i), bw) for i, bw in enumerate(bandwidths))
        name_of = {level.bandwidth_mbps: level.name for level in levels}
        base_latency, base_loss = comm.latency_ms[0], comm.loss[0]
        settings = [LinkSetting(f"bw={'inf' if bw is None else f'{bw:g}'}", "bandwidth", bw, base_latency, base_loss,
                                name_of[bw]) for bw in comm.bandwidth_mbps]
        settings += [LinkSetting(f"lat={lat:g}", "latency", None, lat, base_loss, name_of[None])
                     for lat in comm.latency_ms]
        settings += [LinkSetting(f"loss={loss:g}", "loss", None, base_latency, loss, name_of[None])
                     for loss in comm.loss]
        return cls(levels, tuple(settings), scenario.seed)

    def latent_seed(self, frame_index: int, cav: int) -> int:
        """The seed of the latent draws for one vehicle's frame: a rerun gives the same candidates,
        and the ego's feature-level strategies draw theirs from the same seed."""
        return (self.seed * 1_000_003 + frame_index) * 1_009 + cav
