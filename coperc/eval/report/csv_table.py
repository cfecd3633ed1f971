"""results.csv of one run: one row per (setting, strategy), every scalar flattened
(``iou_opv2v_vehicle``, ..., ``iou_cvt_lane``, ``mean_iou``, ``bytes_per_frame``, ...).
A missing value (None) is an empty cell."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from coperc.eval.report.common import classes, codecs_str
from coperc.eval.results import ResultRow, RunResults, SettingRow
from coperc.files import write_text_atomic

SETTING_COLUMNS = ("sweep", "bandwidth_mbps", "latency_ms", "loss")


def _cell(v: object) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(float(v))   # a numpy float's repr names its type
    return str(v)


def _columns(names: list[str]) -> list[str]:
    return (["setting", *SETTING_COLUMNS, "strategy"] + [f"iou_opv2v_{c}" for c in names]
            + [f"iou_cvt_{c}" for c in names]
            + ["mean_iou", "bytes_per_frame", "codec", "codecs", "delivered", "late", "lost",
               "payload", "out_of_range", "not_sent"])


def _flat(row: ResultRow, setting: SettingRow | None, names: list[str]) -> list[object]:
    return ([row.setting] + [None if setting is None else getattr(setting, c) for c in SETTING_COLUMNS]
            + [row.strategy] + [row.iou_opv2v.get(c) for c in names] + [row.iou_cvt.get(c) for c in names]
            + [row.mean_iou, row.bytes_per_frame, row.codec,
               codecs_str(row, sep=";", times="=") if row.codecs else None,
               row.delivered, row.late, row.lost, row.payload, row.out_of_range, row.not_sent])


def write_csv(results: RunResults, path: Path) -> Path:
    """Write results.csv (atomically); returns its path."""
    names = classes(results)
    settings = {s.id: s for s in results.settings}
    text = io.StringIO(newline="")
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(_columns(names))
    for row in results.results:
        writer.writerow([_cell(v) for v in _flat(row, settings.get(row.setting), names)])
    return write_text_atomic(path, text.getvalue())
