"""The report's plots: IoU against each swept link parameter, and bytes on the wire against the
budget of each bandwidth. Matplotlib's object API only (no pyplot: no global backend state)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from coperc.eval.report.common import (EGO, SWEEPS, classes, fmt_g, iou, lookup, strategies, sweep_settings,
                                       unique)
from coperc.eval.results import RunResults, SettingRow


def _new_figure(ncols: int, width_per: float = 4.2, height: float = 3.6) -> tuple[Any, Any]:
    from matplotlib.figure import Figure  # no pyplot: no global backend state, Agg canvas
    fig = Figure(figsize=(width_per * ncols, height), dpi=100, layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, axes


def _bandwidth_positions(settings: list[SettingRow]) -> tuple[list[float], list[str], float | None]:
    """x positions on a log axis (unlimited at the right end), tick labels, x of 'unlimited'."""
    finite = [s.bandwidth_mbps for s in settings if s.bandwidth_mbps is not None and s.bandwidth_mbps > 0]
    x_inf = (max(finite) * 4.0) if finite else 1.0
    xs, labels = [], []
    for s in settings:
        v = s.bandwidth_mbps
        if v is None or v <= 0:
            xs.append(x_inf)
            labels.append("∞")
        else:
            xs.append(v)
            labels.append(fmt_g(v))
    return xs, labels, (x_inf if "∞" in labels else None)


def _set_log_ticks(ax: Any, xs: list[float], labels: list[str], x_inf: float | None) -> None:
    from matplotlib.ticker import NullFormatter, NullLocator
    ax.set_xscale("log")
    ticks = unique(zip(xs, labels))
    ax.set_xticks([t for t, _ in ticks], [lab for _, lab in ticks])
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_minor_formatter(NullFormatter())
    if x_inf is not None and len(xs) > 1:
        finite = [x for x, lab in zip(xs, labels) if lab != "∞"]
        if finite:  # mark the break between the finite levels and 'unlimited'
            ax.axvline(math.sqrt(max(finite) * x_inf), color="0.8", lw=0.8, ls=":")
    if xs and min(xs) > 0:
        ax.set_xlim(min(xs) / 1.5, max(xs) * 1.5)


def plot_iou_sweep(results: RunResults, sweep: str, path: Path) -> Path:
    """One panel per class: IoU of every strategy over the sweep's settings ("ego" a dashed line)."""
    field, xlabel, _ = SWEEPS[sweep]
    settings = sweep_settings(results, sweep)
    rows = lookup(results)
    if sweep == "bandwidth":
        xs, labels, x_inf = _bandwidth_positions(settings)
    else:
        xs = [getattr(s, field) for s in settings]
        labels, x_inf = [fmt_g(x) for x in xs], None
    names = classes(results)
    fig, axes = _new_figure(len(names))
    for ax, cls in zip(axes, names):
        top = 0.0
        for i, strat in enumerate(strategies(results)):
            ys = [iou(rows.get((s.id, strat)), cls) for s in settings]
            vals = [y for y in ys if y is not None]
            if not vals:
                continue
            top = max(top, max(vals))
            if strat == EGO:
                ax.axhline(float(np.mean(vals)), color="0.35", ls="--", lw=1.4, label="ego (no fusion)")
                continue
            ax.plot(xs, [np.nan if y is None else y for y in ys], marker="o", ms=4, lw=1.6, label=strat,
                    color=f"C{i % 10}")
        if sweep == "bandwidth":
            _set_log_ticks(ax, xs, labels, x_inf)
            ax.set_xlabel(xlabel + ("; ∞ = unlimited" if x_inf is not None else ""))
        else:
            ax.set_xlabel(xlabel)
            ticks = unique(zip(xs, labels))
            if ticks:
                ax.set_xticks([t for t, _ in ticks], [lab for _, lab in ticks])
        ax.set_ylim(0.0, min(1.0, top * 1.15 + 0.02) if top > 0 else 1.0)
        ax.set_title(cls)
        ax.set_ylabel("IoU (OPV2V-style)")
        ax.grid(True, alpha=0.3)
    handles, legend = axes[0].get_legend_handles_labels()
    if handles:
        axes[-1].legend(handles, legend, fontsize="small", loc="best")
    fig.suptitle(f"IoU vs {sweep} — {results.scenario}")
    fig.savefig(path)
    return path


def has_bytes(results: RunResults, settings: list[SettingRow]) -> bool:
    """Whether any strategy sent anything under one of `settings`."""
    ids = {s.id for s in settings}
    return any(r.bytes_per_frame is not None for r in results.results if r.setting in ids)


def plot_bytes(results: RunResults, path: Path) -> Path:
    """Bytes per message of every strategy over the bandwidth sweep, against each level's budget."""
    settings = sweep_settings(results, "bandwidth")
    rows = lookup(results)
    xs, labels, x_inf = _bandwidth_positions(settings)
    rate = float(results.frame_rate)
    fig, axes = _new_figure(1, width_per=6.0, height=4.2)
    ax = axes[0]
    finite = sorted({x for x, lab in zip(xs, labels) if lab != "∞"})
    if finite:
        bx = np.geomspace(finite[0] / 1.5, finite[-1] * 1.5, 50)
        ax.plot(bx, bx * 1e6 / 8 / rate, color="k", ls="--", lw=1.2, label=f"budget ({fmt_g(rate)} frames/s)")
    for i, strat in enumerate(strategies(results)):
        found = [rows.get((s.id, strat)) for s in settings]
        ys = [None if row is None else row.bytes_per_frame for row in found]
        if all(y is None or y <= 0 for y in ys):
            continue
        py = [np.nan if (y is None or y <= 0) else y for y in ys]
        ax.plot(xs, py, marker="o", ms=4, lw=1.6, label=strat, color=f"C{i % 10}")
    _set_log_ticks(ax, xs, labels, x_inf)
    ax.set_yscale("log")
    ax.set_xlabel("bandwidth (Mbps, log" + ("; ∞ = unlimited)" if x_inf is not None else ")"))
    ax.set_ylabel("bytes per frame per link (wire, log)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small", loc="best")
    ax.set_title(f"Bytes on the wire vs budget — {results.scenario}")
    fig.savefig(path)
    return path
