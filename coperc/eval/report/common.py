"""What the report's Markdown, CSV and plots share: the sweeps, the lookups and the formats.

Strategies are not hard-coded: they are taken in the order first seen in the results' rows;
"ego" (no fusion) is the reference. A missing value (None) shows as "—" in tables.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TypeVar

from coperc.eval.results import ResultRow, RunResults, SettingRow

DEFAULT_CLASSES = ("vehicle", "drivable", "lane")
CLASS_ABBREV = {"vehicle": "veh", "drivable": "drv", "lane": "lane"}
EGO = "ego"
SWEEPS = {  # sweep name -> (setting field, axis label, plot file)
    "bandwidth": ("bandwidth_mbps", "bandwidth (Mbps, log)", "iou_vs_bandwidth.png"),
    "latency": ("latency_ms", "latency (ms)", "iou_vs_latency.png"),
    "loss": ("loss", "loss rate", "iou_vs_loss.png"),
}
BYTES_PLOT = "bytes_vs_bandwidth.png"
MISSING = "—"

T = TypeVar("T")


def unique(items: Iterable[T]) -> list[T]:
    """`items` without repeats, in the order first seen."""
    return list(dict.fromkeys(items))


def strategies(results: RunResults) -> list[str]:
    """The strategies, in the order first seen in the rows."""
    return unique(r.strategy for r in results.results)


def classes(results: RunResults) -> list[str]:
    """The classes scored: vehicle, drivable, lane first, then any other in the order first seen."""
    found = unique(k for r in results.results for k in (*r.iou_opv2v, *r.iou_cvt))
    if not found:
        return list(DEFAULT_CLASSES)
    known = [c for c in DEFAULT_CLASSES if c in found]
    return known + [c for c in found if c not in known]


def lookup(results: RunResults) -> dict[tuple[str, str], ResultRow]:
    """(setting id, strategy) -> result row; the first one wins if repeated."""
    out: dict[tuple[str, str], ResultRow] = {}
    for r in results.results:
        out.setdefault((r.setting, r.strategy), r)
    return out


def iou(row: ResultRow | None, cls: str) -> float | None:
    """The OPV2V-style IoU of class `cls` in `row` (None when missing)."""
    return None if row is None else row.iou_opv2v.get(cls)


def sweep_settings(results: RunResults, sweep: str) -> list[SettingRow]:
    """Settings of one sweep, ordered by their swept value (bandwidth: unlimited last)."""
    field = SWEEPS[sweep][0]

    def key(s: SettingRow) -> tuple[int, float]:  # null last: for bandwidth that is 'unlimited'
        v = getattr(s, field)
        return (1, 0.0) if v is None else (0, v)
    by_id = {s.id: s for s in results.settings}   # the last of a repeated id wins
    return sorted((s for s in by_id.values() if s.sweep == sweep), key=key)


def sweep_names(results: RunResults) -> list[str]:
    """The sweeps the settings cover, in the order bandwidth, latency, loss."""
    found = {s.sweep for s in results.settings}
    return [s for s in SWEEPS if s in found]


def fmt_g(v: float) -> str:
    """A number as short as it reads: 1, 0.5, 27."""
    return f"{v:g}"


def level_labels(sweep: str, settings: Sequence[SettingRow]) -> list[str]:
    """Column labels of a sweep's settings ("1 Mbps", "100 ms", "loss 0.2"), with the setting id
    added where two would read the same."""
    def label(s: SettingRow) -> str:
        if sweep == "bandwidth":
            return "unlimited" if s.bandwidth_mbps is None else f"{fmt_g(s.bandwidth_mbps)} Mbps"
        if sweep == "latency":
            return f"{fmt_g(s.latency_ms)} ms"
        return f"loss {fmt_g(s.loss)}"
    labels = [label(s) for s in settings]
    return [f"{lab} ({s.id})" if labels.count(lab) > 1 else lab for lab, s in zip(labels, settings)]


def f3(v: float | None) -> str:
    """Three decimals, or "—"."""
    return MISSING if v is None else f"{v:.3f}"


def count_str(v: float | None) -> str:
    """An integer as an integer, another number as short as it reads, None as "—"."""
    if v is None:
        return MISSING
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


def bytes_str(v: float | None) -> str:
    """Bytes with thousands separators, or "—"."""
    return MISSING if v is None else f"{float(v):,.0f}"


def codecs_str(row: ResultRow, sep: str = ", ", times: str = " ×") -> str:
    """The codecs a row's messages used, with their counts ("float32 ×36"); its codec, or "—"."""
    if row.codecs:
        return sep.join(f"{k}{times}{count_str(v)}" for k, v in row.codecs.items())
    return MISSING if row.codec in (None, "") else str(row.codec)
