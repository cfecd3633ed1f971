"""Turn the results of one `coperc run` into a CSV, a Markdown report and plots.

`write_report(results, out_dir)` takes the `RunResults` a run saves as results.json and writes

- ``results.csv``: one row per (setting, strategy), every scalar flattened (`csv_table`);
- ``report.md``: tables per sweep, bus, faults, timing, pictures, embedded plots (`markdown`);
- ``plots/iou_vs_bandwidth.png``, ``plots/iou_vs_latency.png``, ``plots/iou_vs_loss.png``
  (each only when that sweep has at least two settings) and ``plots/bytes_vs_bandwidth.png``
  (when the bandwidth sweep has any bytes to show) (`plots`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from coperc.eval.report.common import BYTES_PLOT, SWEEPS, sweep_settings
from coperc.eval.report.csv_table import write_csv
from coperc.eval.report.markdown import markdown
from coperc.eval.report.plots import has_bytes, plot_bytes, plot_iou_sweep
from coperc.eval.results import RunResults
from coperc.files import write_text_atomic


def write_report(results: RunResults, out_dir: Path | str) -> dict[str, Path]:
    """Write results.csv, report.md and plots/*.png into `out_dir`; return name -> path.

    Names are the file names: "results.csv", "report.md", "iou_vs_bandwidth.png", ... Plots
    for a sweep appear only when it has >= 2 settings; "bytes_vs_bandwidth.png" when the
    bandwidth sweep has any bytes per frame. Plots of ours left over from an earlier report in
    the same folder that this run does not produce are removed, so report.md never disagrees
    with plots/.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_dir = out_dir / "plots"
    out: dict[str, Path] = {"results.csv": write_csv(results, out_dir / "results.csv")}

    wanted: list[tuple[str, Callable[[Path], Path]]] = []
    for sweep in SWEEPS:
        if len(sweep_settings(results, sweep)) >= 2:
            wanted.append((SWEEPS[sweep][2], lambda p, s=sweep: plot_iou_sweep(results, s, p)))
    bandwidth = sweep_settings(results, "bandwidth")
    if bandwidth and has_bytes(results, bandwidth):
        wanted.append((BYTES_PLOT, lambda p: plot_bytes(results, p)))

    plots: dict[str, Path] = {}
    if wanted:
        plot_dir.mkdir(parents=True, exist_ok=True)
    for name, draw in wanted:
        plots[name] = draw(plot_dir / name)
    for name in [SWEEPS[s][2] for s in SWEEPS] + [BYTES_PLOT]:
        stale = plot_dir / name
        if name not in plots and stale.is_file():
            stale.unlink()

    out["report.md"] = write_text_atomic(out_dir / "report.md", markdown(results, out_dir, plots))
    out.update(plots)
    return out


__all__ = ["write_report"]
