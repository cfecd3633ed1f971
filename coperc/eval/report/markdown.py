"""report.md of one run: header, how to read it, a table per sweep, bus, faults, timing,
pictures and the embedded plots."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from coperc.eval.report.common import (CLASS_ABBREV, MISSING, bytes_str, classes, codecs_str, count_str, f3, iou,
                                       level_labels, lookup, strategies, sweep_names, sweep_settings)
from coperc.eval.results import ResultRow, RunResults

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


def _md_table(header: Sequence[str], body: Sequence[Sequence[str]]) -> list[str]:
    def esc(s: str) -> str:
        return str(s).replace("|", "\\|")
    lines = ["| " + " | ".join(esc(h) for h in header) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in body]
    return lines


def _shown(value: object) -> str:
    return MISSING if value in (None, "") else str(value)


def _header_lines(results: RunResults) -> list[str]:
    wc = results.wall_clock
    wall = f"{wc.seconds:.1f} s ({wc.frames_per_s:.2f} frames/s)"
    cavs = ", ".join(str(c) for c in results.cavs) if results.cavs else MISSING
    lines = [f"# Collaborative perception run: {results.scenario}", ""]
    if not results.complete:
        lines += [f"**Incomplete run:** it stopped after {results.frames_done} of {results.frames} frames "
                  f"({results.stopped or 'interrupted'}); every figure below covers those frames only.", ""]
    scenario = _shown(results.scenario) + (f" (`{results.scenario_file}`)" if results.scenario_file else "")
    items = [("Scenario", scenario), ("Frames", _shown(results.frames)), ("Ego vehicle", _shown(results.ego)),
             ("CAVs", cavs), ("Seed", _shown(results.seed)),
             ("Checkpoint", f"`{results.checkpoint}`" if results.checkpoint else MISSING),
             ("Samples", _shown(results.samples)), ("Wall time", wall)]
    return lines + [f"- **{k}:** {v}" for k, v in items] + [""]


def _sweep_section(results: RunResults, sweep: str) -> list[str]:
    settings = sweep_settings(results, sweep)
    if not settings:
        return []
    names = classes(results)
    rows = lookup(results)
    order = strategies(results)
    labels = level_labels(sweep, settings)
    cls_hdr = " / ".join(CLASS_ABBREV.get(c, c[:4]) for c in names)
    lines = [f"## {sweep.capitalize()} sweep", "",
             f"IoU per class (OPV2V-style), cells: {cls_hdr}.", ""]
    body = []
    for strat in order:
        cells = []
        for s in settings:
            row = rows.get((s.id, strat))
            cells.append(MISSING if row is None else " / ".join(f3(iou(row, c)) for c in names))
        body.append([strat] + cells)
    lines += _md_table(["strategy"] + labels, body) + [""]

    # Every strategy that fuses the same payload kind sees the same link in a setting: one row
    # per level and payload (maps for map-level strategies, features for feature-level ones).
    lines += [f"Traffic per {sweep} level (bytes per message on the wire, per link per frame; "
              "the same for every strategy that fuses that payload):", ""]
    body = []
    for lab, s in zip(labels, settings):
        found = [r for r in (rows.get((s.id, strat)) for strat in order) if r is not None]
        if not found:
            continue
        by_payload: dict[str | None, ResultRow] = {}
        for r in found:
            if r.bytes_per_frame is not None:
                by_payload.setdefault(r.payload, r)
        for payload, row in (by_payload or {None: found[0]}).items():
            body.append([lab, payload or MISSING, bytes_str(row.bytes_per_frame), codecs_str(row),
                         count_str(row.delivered), count_str(row.late), count_str(row.lost),
                         count_str(row.out_of_range), count_str(row.not_sent)])
    lines += _md_table([sweep, "payload", "bytes/frame", "codec(s)", "delivered", "late", "lost", "out of range",
                        "not sent (nothing fit)"], body) + [""]
    return lines


def _bus_section(results: RunResults) -> list[str]:
    bus = results.bus
    lat = bus.latency_ms

    def ms(v: float | None) -> str:
        return MISSING if v is None else f"{v:.2f} ms"
    lines = ["## Bus", "",
             f"- **Measured Zenoh latency:** mean {ms(lat.mean)}, p50 {ms(lat.p50)}, p95 {ms(lat.p95)}",
             f"- **Messages:** {count_str(bus.messages)}",
             f"- **Bytes:** {bytes_str(bus.bytes)}",
             f"- **Malformed messages dropped:** {count_str(bus.malformed)}"]
    reasons = _drop_reasons(bus.malformed_by_reason)
    if reasons:
        lines.append(f"- **Dropped, by reason:** {reasons}")
    lines.append(f"- **authenticated:** {bus.authenticated}")
    return lines + [""]


def _drop_reasons(by_reason: Mapping[str, int]) -> str:
    """"reason n, ..." of the non-zero counts of a {reason: count} map, most first; "" if none."""
    counts = sorted(((k, v) for k, v in by_reason.items() if v > 0), key=lambda kv: (-kv[1], kv[0]))
    return ", ".join(f"{k} {count_str(v)}" for k, v in counts)


def _faults_section(results: RunResults) -> list[str]:
    lines = ["## Faults", ""]
    if not results.faults:
        return lines + ["none", ""]
    for f in results.faults:
        lines.append(f"- vehicle {f.vehicle} {f.event} at frame {f.frame} (slot: {f.slot})")
    return lines + [""]


def _timing_section(results: RunResults) -> list[str]:
    lines = ["## Where the time goes", ""]
    if not results.timing:
        return lines + ["Not recorded.", ""]
    stages = [(k[:-3] if k.endswith("_ms") else k, v) for k, v in results.timing.items()]
    given = dict(stages).get("total")  # a stage named total is the total: don't count it twice
    stages = [(k, v) for k, v in stages if k != "total"]
    total = given if given is not None else sum(v for _, v in stages)
    body = [[k, f"{v:.1f}", MISSING if total <= 0 else f"{100 * v / total:.0f} %"] for k, v in stages]
    body.append(["**total**", f"{total:.1f}", "100 %" if total > 0 else MISSING])
    lines += ["Milliseconds per frame.", ""] + _md_table(["stage", "ms / frame", "share"], body) + [""]
    if results.fusion_cost:
        cost = [[name, f"{c.ms:.1f}", f"{c.calls:.1f}"] for name, c in results.fusion_cost.items()]
        lines += ["The fuse stage by strategy: its milliseconds per frame, and how many times it fused per "
                  "frame (link settings that delivered the same inputs share one fusion).", ""]
        lines += _md_table(["strategy", "fuse ms / frame", "fusions / frame"], cost) + [""]
    return lines


def _link(target: str, out_dir: Path) -> str:
    p = Path(target)
    if p.is_absolute():
        try:
            return Path(os.path.relpath(p, out_dir)).as_posix()
        except ValueError:
            return p.as_posix()
    return p.as_posix()


def _pictures_section(results: RunResults, out_dir: Path, plots: Mapping[str, Path]) -> list[str]:
    lines = ["## Pictures", ""]
    if results.pictures:
        lines += [f"- [{Path(p).name}]({_link(p, out_dir)})" for p in results.pictures]
    else:
        lines.append("No pictures saved.")
    lines.append("")
    if plots:
        lines += ["## Plots", ""]
        for name, path in plots.items():
            rel = Path(os.path.relpath(path, out_dir)).as_posix()
            lines += [f"![{Path(name).stem.replace('_', ' ')}]({rel})", ""]
    return lines


def markdown(results: RunResults, out_dir: Path, plots: Mapping[str, Path]) -> str:
    """report.md's text; `plots`: plot file name -> its path, embedded in that order."""
    lines = _header_lines(results)
    lines += ["## How to read this", "", HOW_TO_READ, ""]
    for sweep in sweep_names(results):
        lines += _sweep_section(results, sweep)
    lines += _bus_section(results) + _faults_section(results) + _timing_section(results)
    lines += _pictures_section(results, out_dir, plots)
    return "\n".join(lines).rstrip() + "\n"
