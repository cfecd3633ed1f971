"""Turn the results of one `coperc run` into a CSV, a Markdown report and plots.

`write_report(results, out_dir)` takes the dict a run saves as results.json and writes

- ``results.csv``: one row per (setting, strategy), every scalar flattened
  (``iou_opv2v_vehicle``, ..., ``iou_cvt_lane``, ``mean_iou``, ``bytes_per_frame``, ...);
- ``report.md``: tables per sweep, bus, faults, timing, pictures, embedded plots;
- ``plots/iou_vs_bandwidth.png``, ``plots/iou_vs_latency.png``, ``plots/iou_vs_loss.png``
  (each only when that sweep has at least two settings) and ``plots/bytes_vs_bandwidth.png``
  (when the bandwidth sweep has any bytes to show).

`write_json(results, path)` writes JSON deterministically: sorted keys, NaN/inf -> null.

Floats may be NaN and any value may be null; both mean "missing" and show as blanks in the
CSV, as "—" in tables and as gaps in plots. Strategies are not hard-coded: they are taken in
the order first seen in ``results["results"]``; "ego" (no fusion) is drawn as a dashed
reference line.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from coperc.files import write_text_atomic

DEFAULT_CLASSES = ("vehicle", "drivable", "lane")
CLASS_ABBREV = {"vehicle": "veh", "drivable": "drv", "lane": "lane"}
EGO = "ego"
DEFAULT_FRAME_RATE = 10.0  # coperc.config default; used for the budget line when results lack it
SWEEPS = {  # sweep name -> (setting field, axis label, plot file)
    "bandwidth": ("bandwidth_mbps", "bandwidth (Mbps, log)", "iou_vs_bandwidth.png"),
    "latency": ("latency_ms", "latency (ms)", "iou_vs_latency.png"),
    "loss": ("loss", "loss rate", "iou_vs_loss.png"),
}
BYTES_PLOT = "bytes_vs_bandwidth.png"
MISSING = "—"

HOW_TO_READ = (
    "IoU (intersection over union) is computed separately for each class — vehicle, drivable "
    "area and lane boundaries — of the ego vehicle's fused BEV map against the ground truth. "
    "The main figures are OPV2V-style: IoU is computed per frame and then averaged over the "
    "frames in which the class is present (frames where it is undefined are skipped); the "
    "CVT-style figures in results.csv instead sum the counts over all frames first. "
    "\"ego\" is the ego vehicle alone, without anything received, and is the reference every "
    "fusion strategy should beat. Bytes are on-the-wire bytes per message (one message per "
    "CAV link per frame), including the 96-byte header. Delivered counts messages that "
    "arrived; late ones (a subset) arrived after the next frame had begun, so they were fused a "
    "frame or more later, warped from where their sender was; lost ones the link dropped; out "
    "of range ones travelled farther than the communication range; not sent counts frames "
    "where no representation fitted the budget. A message that fills a frame's whole budget "
    "takes a whole frame to transmit, so it arrives late. A \"—\" means the value is missing "
    "(nothing was sent, or the metric is undefined)."
)


# ---------------------------------------------------------------- small helpers


def _num(x: Any) -> float | None:
    """A finite float, or None for null / NaN / inf / non-numbers."""
    if x is None or isinstance(x, bool):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _clean(obj: Any) -> Any:
    """Plain JSON types: NaN/inf -> None, tuples -> lists, numpy scalars -> Python, Path -> str."""
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.generic):
        return _clean(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(results: Mapping[str, Any], path: Path | str) -> Path:
    """Write `results` as JSON: sorted keys, 2-space indent, NaN/inf -> null, trailing newline.

    The same dict always gives the same bytes.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_clean(results), sort_keys=True, indent=2, allow_nan=False,
                      ensure_ascii=False)
    return write_text_atomic(path, text + "\n")


def _unique(items) -> list:
    seen: dict = {}
    for it in items:
        seen.setdefault(it, None)
    return list(seen)


def _rows(results: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    return [r for r in (results.get("results") or []) if isinstance(r, Mapping)]


def _strategies(results) -> list[str]:
    return _unique(str(r.get("strategy")) for r in _rows(results))


def _classes(results) -> list[str]:
    found = _unique(k for r in _rows(results) for key in ("iou_opv2v", "iou_cvt")
                    for k in (r.get(key) or {}) if isinstance(r.get(key), Mapping))
    if not found:
        return list(DEFAULT_CLASSES)
    known = [c for c in DEFAULT_CLASSES if c in found]
    return known + [c for c in found if c not in known]


def _settings(results) -> dict[str, Mapping[str, Any]]:
    return {str(s.get("id")): s for s in (results.get("settings") or []) if isinstance(s, Mapping)}


def _lookup(results) -> dict[tuple[str, str], Mapping[str, Any]]:
    """(setting id, strategy) -> result row; the first one wins if repeated."""
    out: dict = {}
    for r in _rows(results):
        out.setdefault((str(r.get("setting")), str(r.get("strategy"))), r)
    return out


def _iou(row: Mapping[str, Any] | None, cls: str, style: str = "iou_opv2v") -> float | None:
    if not row or not isinstance(row.get(style), Mapping):
        return None
    return _num(row[style].get(cls))


def _sweep_settings(results, sweep: str) -> list[Mapping[str, Any]]:
    """Settings of one sweep, ordered by their swept value (bandwidth: unlimited last)."""
    field = SWEEPS[sweep][0] if sweep in SWEEPS else None
    members = [s for s in _settings(results).values() if s.get("sweep") == sweep]
    if field is None:
        return members

    def key(s):  # null last: for bandwidth that is 'unlimited'
        v = _num(s.get(field))
        return (1, 0.0) if v is None else (0, v)
    return sorted(members, key=key)


def _sweep_names(results) -> list[str]:
    found = _unique(s.get("sweep") for s in _settings(results).values() if s.get("sweep"))
    return [s for s in SWEEPS if s in found] + [s for s in found if s not in SWEEPS]


def _fmt_g(v: float) -> str:
    return f"{v:g}"


def _level_label(sweep: str, setting: Mapping[str, Any]) -> str:
    if sweep == "bandwidth":
        v = _num(setting.get("bandwidth_mbps"))
        return "unlimited" if v is None else f"{_fmt_g(v)} Mbps"
    if sweep == "latency":
        v = _num(setting.get("latency_ms"))
        return MISSING if v is None else f"{_fmt_g(v)} ms"
    if sweep == "loss":
        v = _num(setting.get("loss"))
        return MISSING if v is None else f"loss {_fmt_g(v)}"
    return str(setting.get("id"))


def _level_labels(sweep: str, settings: Sequence[Mapping[str, Any]]) -> list[str]:
    labels = [_level_label(sweep, s) for s in settings]
    counts = {lab: labels.count(lab) for lab in labels}
    return [f"{lab} ({s.get('id')})" if counts[lab] > 1 else lab for lab, s in zip(labels, settings)]


def _f3(v: float | None) -> str:
    return MISSING if v is None else f"{v:.3f}"


def _int_or_missing(x: Any) -> str:
    v = _num(x)
    if v is None:
        return MISSING
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


def _bytes_str(x: Any) -> str:
    v = _num(x)
    return MISSING if v is None else f"{v:,.0f}"


def _codecs_str(row: Mapping[str, Any], sep: str = ", ", times: str = " ×") -> str:
    codecs = row.get("codecs")
    if isinstance(codecs, Mapping) and codecs:
        return sep.join(f"{k}{times}{_int_or_missing(v)}" for k, v in codecs.items())
    codec = row.get("codec")
    return MISSING if codec in (None, "") else str(codec)


def _md_table(header: Sequence[str], body: Sequence[Sequence[str]]) -> list[str]:
    esc = lambda s: str(s).replace("|", "\\|")
    lines = ["| " + " | ".join(esc(h) for h in header) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in body]
    return lines


# ---------------------------------------------------------------- CSV


def _scalar_csv(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if math.isfinite(v) else ""
    if isinstance(v, (list, tuple, Mapping)):
        return json.dumps(_clean(v), sort_keys=True)
    return str(v)


def _flatten(prefix: str, v: Any, out: dict[str, Any]) -> None:
    if isinstance(v, Mapping):
        for k, sub in v.items():
            _flatten(f"{prefix}_{k}", sub, out)
    else:
        out[prefix] = v


def _csv_rows(results) -> tuple[list[str], list[dict[str, str]]]:
    settings = _settings(results)
    classes = _classes(results)
    setting_cols = _unique(["sweep", "bandwidth_mbps", "latency_ms", "loss"]
                           + [k for s in settings.values() for k in s if k != "id"])
    setting_cols = [c for c in setting_cols if any(c in s for s in settings.values())]
    fixed = (["setting"] + setting_cols + ["strategy"]
             + [f"iou_opv2v_{c}" for c in classes] + [f"iou_cvt_{c}" for c in classes]
             + ["mean_iou", "bytes_per_frame", "codec", "codecs", "delivered", "late", "lost"])
    rows = []
    for r in _rows(results):
        flat: dict[str, Any] = {}
        sid = str(r.get("setting"))
        flat["setting"] = sid
        for c in setting_cols:
            flat[c] = settings.get(sid, {}).get(c)
        for k, v in r.items():
            if k in ("setting",):
                continue
            if k == "codecs":
                flat["codecs"] = (_codecs_str(r, sep=";", times="=")
                                  if isinstance(v, Mapping) and v else None)
            elif k in ("iou_opv2v", "iou_cvt") and not isinstance(v, Mapping):
                continue
            else:
                _flatten(k, v, flat)
        rows.append(flat)
    extras = _unique(k for f in rows for k in f if k not in fixed)
    columns = fixed + extras
    return columns, [{c: _scalar_csv(f.get(c)) for c in columns} for f in rows]


def _write_csv(results, path: Path) -> Path:
    columns, rows = _csv_rows(results)
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return write_text_atomic(path, text.getvalue())


# ---------------------------------------------------------------- plots


def _new_figure(ncols: int, width_per: float = 4.2, height: float = 3.6):
    from matplotlib.figure import Figure  # no pyplot: no global backend state, Agg canvas
    fig = Figure(figsize=(width_per * ncols, height), dpi=100, layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, axes


def _bandwidth_positions(settings) -> tuple[list[float], list[str], float | None]:
    """x positions on a log axis (unlimited at the right end), tick labels, x of 'unlimited'."""
    finite = [v for v in (_num(s.get("bandwidth_mbps")) for s in settings) if v is not None and v > 0]
    x_inf = (max(finite) * 4.0) if finite else 1.0
    xs, labels = [], []
    for s in settings:
        v = _num(s.get("bandwidth_mbps"))
        if v is None or v <= 0:
            xs.append(x_inf)
            labels.append("∞")
        else:
            xs.append(v)
            labels.append(_fmt_g(v))
    return xs, labels, (x_inf if "∞" in labels else None)


def _set_log_ticks(ax, xs, labels, x_inf) -> None:
    from matplotlib.ticker import NullFormatter, NullLocator
    ax.set_xscale("log")
    ticks = _unique(zip(xs, labels))
    ax.set_xticks([t for t, _ in ticks], [lab for _, lab in ticks])
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_minor_formatter(NullFormatter())
    if x_inf is not None and len(xs) > 1:
        finite = [x for x, lab in zip(xs, labels) if lab != "∞"]
        if finite:  # mark the break between the finite levels and 'unlimited'
            ax.axvline(math.sqrt(max(finite) * x_inf), color="0.8", lw=0.8, ls=":")
    if xs and min(xs) > 0:
        ax.set_xlim(min(xs) / 1.5, max(xs) * 1.5)


def _plot_iou_sweep(results, sweep: str, path: Path) -> Path:
    field, xlabel, _ = SWEEPS[sweep]
    settings = _sweep_settings(results, sweep)
    classes = _classes(results)
    lookup = _lookup(results)
    strategies = _strategies(results)
    if sweep == "bandwidth":
        xs, labels, x_inf = _bandwidth_positions(settings)
    else:
        xs = [_num(s.get(field)) for s in settings]
        labels, x_inf = [_fmt_g(x) if x is not None else "" for x in xs], None
    fig, axes = _new_figure(len(classes))
    for ax, cls in zip(axes, classes):
        top = 0.0
        for i, strat in enumerate(strategies):
            ys = [_iou(lookup.get((str(s.get("id")), strat)), cls) for s in settings]
            pts = [(x, y) for x, y in zip(xs, ys) if x is not None]
            vals = [y for _, y in pts if y is not None]
            if not vals:
                continue
            top = max(top, max(vals))
            if strat == EGO:
                ax.axhline(float(np.mean(vals)), color="0.35", ls="--", lw=1.4,
                           label="ego (no fusion)")
                continue
            px = [x for x, _ in pts]
            py = [np.nan if y is None else y for _, y in pts]
            ax.plot(px, py, marker="o", ms=4, lw=1.6, label=strat, color=f"C{i % 10}")
        if sweep == "bandwidth":
            _set_log_ticks(ax, xs, labels, x_inf)
            ax.set_xlabel(xlabel + ("; ∞ = unlimited" if x_inf is not None else ""))
        else:
            ax.set_xlabel(xlabel)
            ticks = _unique((x, lab) for x, lab in zip(xs, labels) if x is not None)
            if ticks:
                ax.set_xticks([t for t, _ in ticks], [lab for _, lab in ticks])
        ax.set_ylim(0.0, min(1.0, top * 1.15 + 0.02) if top > 0 else 1.0)
        ax.set_title(cls)
        ax.set_ylabel("IoU (OPV2V-style)")
        ax.grid(True, alpha=0.3)
    handles, names = axes[0].get_legend_handles_labels()
    if handles:
        axes[-1].legend(handles, names, fontsize="small", loc="best")
    fig.suptitle(f"IoU vs {sweep} — {results.get('scenario', '')}")
    fig.savefig(path)
    return path


def _has_bytes(results, settings) -> bool:
    ids = {str(s.get("id")) for s in settings}
    return any(_num(r.get("bytes_per_frame")) is not None
               for r in _rows(results) if str(r.get("setting")) in ids)


def _plot_bytes(results, path: Path) -> Path:
    settings = _sweep_settings(results, "bandwidth")
    lookup = _lookup(results)
    xs, labels, x_inf = _bandwidth_positions(settings)
    rate = _num(results.get("frame_rate")) or DEFAULT_FRAME_RATE
    fig, axes = _new_figure(1, width_per=6.0, height=4.2)
    ax = axes[0]
    finite = sorted({x for x, lab in zip(xs, labels) if lab != "∞"})
    if finite:
        bx = np.geomspace(finite[0] / 1.5, finite[-1] * 1.5, 50)
        ax.plot(bx, bx * 1e6 / 8 / rate, color="k", ls="--", lw=1.2,
                label=f"budget ({_fmt_g(rate)} frames/s)")
    for i, strat in enumerate(_strategies(results)):
        ys = [_num((lookup.get((str(s.get("id")), strat)) or {}).get("bytes_per_frame"))
              for s in settings]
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
    ax.set_title(f"Bytes on the wire vs budget — {results.get('scenario', '')}")
    fig.savefig(path)
    return path


# ---------------------------------------------------------------- Markdown


def _header_lines(results) -> list[str]:
    wc = results.get("wall_clock") or {}
    secs, fps = _num(wc.get("seconds")), _num(wc.get("frames_per_s"))
    wall = MISSING if secs is None else f"{secs:.1f} s"
    if fps is not None:
        wall += f" ({fps:.2f} frames/s)"
    cavs = results.get("cavs")
    cav_s = ", ".join(str(c) for c in cavs) if isinstance(cavs, (list, tuple)) and cavs else MISSING
    show = lambda k: MISSING if results.get(k) in (None, "") else str(results.get(k))
    lines = [f"# Collaborative perception run: {results.get('scenario', 'unnamed')}", ""]
    if results.get("complete") is False:
        done = results.get("frames_done")
        lines += [f"**Incomplete run:** it stopped after {MISSING if done is None else done} of "
                  f"{show('frames')} frames ({results.get('stopped') or 'interrupted'}); every figure "
                  f"below covers those frames only.", ""]
    items = [("Scenario", show("scenario") + (f" (`{results['scenario_file']}`)"
                                             if results.get("scenario_file") else "")),
             ("Run id", show("run_id")), ("Frames", show("frames")), ("Ego vehicle", show("ego")),
             ("CAVs", cav_s), ("Seed", show("seed")),
             ("Checkpoint", f"`{results['checkpoint']}`" if results.get("checkpoint") else MISSING),
             ("Samples", show("samples")), ("Wall time", wall)]
    lines += [f"- **{k}:** {v}" for k, v in items if not (k in ("Run id", "Samples") and v == MISSING)]
    return lines + [""]


def _sweep_section(results, sweep: str) -> list[str]:
    settings = _sweep_settings(results, sweep)
    if not settings:
        return []
    classes = _classes(results)
    lookup = _lookup(results)
    strategies = _strategies(results)
    labels = _level_labels(sweep, settings)
    cls_hdr = " / ".join(CLASS_ABBREV.get(c, c[:4]) for c in classes)
    lines = [f"## {sweep.capitalize()} sweep", "",
             f"IoU per class (OPV2V-style), cells: {cls_hdr}.", ""]
    body = []
    for strat in strategies:
        cells = []
        for s in settings:
            row = lookup.get((str(s.get("id")), strat))
            cells.append(MISSING if row is None else
                         " / ".join(_f3(_iou(row, c)) for c in classes))
        body.append([strat] + cells)
    lines += _md_table(["strategy"] + labels, body) + [""]

    # Every strategy that fuses the same payload kind sees the same link in a setting: one row
    # per level and payload (maps for map-level strategies, features for feature-level ones).
    lines += [f"Traffic per {sweep} level (bytes per message on the wire, per link per frame; "
              "the same for every strategy that fuses that payload):", ""]
    body = []
    for lab, s in zip(labels, settings):
        rows = [r for r in (lookup.get((str(s.get("id")), strat)) for strat in strategies) if r is not None]
        if not rows:
            continue
        by_payload: dict[Any, Mapping[str, Any]] = {}
        for r in rows:
            if r.get("bytes_per_frame") is not None:
                by_payload.setdefault(r.get("payload"), r)
        for payload, row in (by_payload or {None: rows[0]}).items():
            body.append([lab, payload or MISSING, _bytes_str(row.get("bytes_per_frame")), _codecs_str(row),
                         _int_or_missing(row.get("delivered")), _int_or_missing(row.get("late")),
                         _int_or_missing(row.get("lost")), _int_or_missing(row.get("out_of_range")),
                         _int_or_missing(row.get("not_sent"))])
    lines += _md_table([sweep, "payload", "bytes/frame", "codec(s)", "delivered", "late", "lost", "out of range",
                        "not sent (nothing fit)"], body) + [""]
    return lines


def _bus_section(results) -> list[str]:
    bus = results.get("bus")
    lines = ["## Bus", ""]
    if not isinstance(bus, Mapping) or not bus:
        return lines + ["Not recorded.", ""]
    lat = bus.get("latency_ms") if isinstance(bus.get("latency_ms"), Mapping) else {}
    ms = lambda k: MISSING if _num(lat.get(k)) is None else f"{_num(lat.get(k)):.2f} ms"
    lines += [f"- **Measured Zenoh latency:** mean {ms('mean')}, p50 {ms('p50')}, p95 {ms('p95')}",
              f"- **Messages:** {_int_or_missing(bus.get('messages'))}",
              f"- **Bytes:** {_bytes_str(bus.get('bytes'))}",
              f"- **Malformed messages dropped:** {_int_or_missing(bus.get('malformed'))}"]
    reasons = _drop_reasons(bus.get("malformed_by_reason"))
    if reasons:
        lines.append(f"- **Dropped, by reason:** {reasons}")
    known = {"latency_ms", "messages", "bytes", "malformed"}
    for k, v in bus.items():
        if k not in known and not isinstance(v, (Mapping, list)):
            lines.append(f"- **{k}:** {v}")
    return lines + [""]


def _drop_reasons(by_reason: Any) -> str:
    """"reason n, ..." of the non-zero counts of a {reason: count} map, most first; "" if none."""
    if not isinstance(by_reason, Mapping):
        return ""
    counts = [(str(k), _num(v)) for k, v in by_reason.items()]
    counts = sorted(((k, v) for k, v in counts if v is not None and v > 0), key=lambda kv: (-kv[1], kv[0]))
    return ", ".join(f"{k} {_int_or_missing(v)}" for k, v in counts)


def _faults_section(results) -> list[str]:
    faults = [f for f in (results.get("faults") or []) if isinstance(f, Mapping)]
    lines = ["## Faults", ""]
    if not faults:
        return lines + ["none", ""]
    for f in faults:
        text = f"vehicle {f.get('vehicle', '?')} {f.get('event', 'fault')}"
        if f.get("frame") is not None:
            text += f" at frame {f.get('frame')}"
        extra = {k: v for k, v in f.items() if k not in ("vehicle", "event", "frame")}
        if extra:
            text += " (" + ", ".join(f"{k}: {v}" for k, v in extra.items()) + ")"
        lines.append(f"- {text}")
    return lines + [""]


def _timing_section(results) -> list[str]:
    timing = results.get("timing")
    lines = ["## Where the time goes", ""]
    if not isinstance(timing, Mapping) or not timing:
        return lines + ["Not recorded.", ""]
    vals = [(k[:-3] if k.endswith("_ms") else k, _num(v)) for k, v in timing.items()]
    given = dict(vals).get("total")  # a run may report its own total; don't count it twice
    vals = [(k, v) for k, v in vals if k != "total"]
    total = given if given is not None else sum(v for _, v in vals if v is not None)
    body = [[k, MISSING if v is None else f"{v:.1f}",
             MISSING if v is None or total <= 0 else f"{100 * v / total:.0f} %"] for k, v in vals]
    body.append(["**total**", f"{total:.1f}", "100 %" if total > 0 else MISSING])
    return lines + ["Milliseconds per frame.", ""] + _md_table(["stage", "ms / frame", "share"],
                                                               body) + [""]


def _link(target: str, out_dir: Path) -> str:
    p = Path(target)
    if p.is_absolute():
        try:
            return Path(os.path.relpath(p, out_dir)).as_posix()
        except ValueError:
            return p.as_posix()
    return p.as_posix()


def _pictures_section(results, out_dir: Path, plots: Mapping[str, Path]) -> list[str]:
    lines = ["## Pictures", ""]
    pics = [str(p) for p in (results.get("pictures") or [])]
    if pics:
        lines += [f"- [{Path(p).name}]({_link(p, out_dir)})" for p in pics]
    else:
        lines.append("No pictures saved.")
    lines.append("")
    if plots:
        lines += ["## Plots", ""]
        for name, path in plots.items():
            rel = Path(os.path.relpath(path, out_dir)).as_posix()
            lines += [f"![{Path(name).stem.replace('_', ' ')}]({rel})", ""]
    return lines


def _markdown(results, out_dir: Path, plots: Mapping[str, Path]) -> str:
    lines = _header_lines(results)
    lines += ["## How to read this", "", HOW_TO_READ, ""]
    for sweep in _sweep_names(results):
        lines += _sweep_section(results, sweep)
    lines += _bus_section(results) + _faults_section(results) + _timing_section(results)
    lines += _pictures_section(results, out_dir, plots)
    return "\n".join(lines).rstrip() + "\n"


# ---------------------------------------------------------------- entry point


def write_report(results: Mapping[str, Any], out_dir: Path | str) -> dict[str, Path]:
    """Write results.csv, report.md and plots/*.png into `out_dir`; return name -> path.

    Names are the file names: "results.csv", "report.md", "iou_vs_bandwidth.png", ... Plots
    for a sweep appear only when it has >= 2 settings; "bytes_vs_bandwidth.png" when the
    bandwidth sweep has any bytes per frame. Plots of ours left over from an earlier report in
    the same folder that this run does not produce are removed, so report.md never disagrees
    with plots/.
    """
    results = _clean(results)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_dir = out_dir / "plots"
    out: dict[str, Path] = {"results.csv": _write_csv(results, out_dir / "results.csv")}

    wanted: list[tuple[str, Any]] = []
    for sweep in SWEEPS:
        if len(_sweep_settings(results, sweep)) >= 2:
            wanted.append((SWEEPS[sweep][2], lambda p, s=sweep: _plot_iou_sweep(results, s, p)))
    bw = _sweep_settings(results, "bandwidth")
    if bw and _has_bytes(results, bw):
        wanted.append((BYTES_PLOT, lambda p: _plot_bytes(results, p)))

    plots: dict[str, Path] = {}
    if wanted:
        plot_dir.mkdir(parents=True, exist_ok=True)
    for name, draw in wanted:
        plots[name] = draw(plot_dir / name)
    for name in [SWEEPS[s][2] for s in SWEEPS] + [BYTES_PLOT]:
        stale = plot_dir / name
        if name not in plots and stale.is_file():
            stale.unlink()

    md = write_text_atomic(out_dir / "report.md", _markdown(results, out_dir, plots))
    out["report.md"] = md
    out.update(plots)
    return out


__all__ = ["write_report", "write_json"]
