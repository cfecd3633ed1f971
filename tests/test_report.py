"""results.json as a type, and the report writer: CSV, Markdown, plots and deterministic JSON from
synthetic results."""

import copy
import csv
import json
import math
import re

import cv2
import pytest

from coperc.eval.report import write_report
from coperc.eval.results import ResultsError, RunResults, write_json

STRATEGIES = ["ego", "mean", "attention"]
CLASSES = ["vehicle", "drivable", "lane"]


def _settings(bandwidth_only=False):
    s = [{"id": "bw1", "sweep": "bandwidth", "bandwidth_mbps": 1.0, "latency_ms": 0.0, "loss": 0.0},
         {"id": "bw10", "sweep": "bandwidth", "bandwidth_mbps": 10.0, "latency_ms": 0.0, "loss": 0.0},
         {"id": "bwinf", "sweep": "bandwidth", "bandwidth_mbps": None, "latency_ms": 0.0, "loss": 0.0}]
    if not bandwidth_only:
        s += [{"id": "lat0", "sweep": "latency", "bandwidth_mbps": None, "latency_ms": 0.0, "loss": 0.0},
              {"id": "lat100", "sweep": "latency", "bandwidth_mbps": None, "latency_ms": 100.0,
               "loss": 0.0},
              {"id": "loss0", "sweep": "loss", "bandwidth_mbps": None, "latency_ms": 0.0, "loss": 0.0},
              {"id": "loss20", "sweep": "loss", "bandwidth_mbps": None, "latency_ms": 0.0, "loss": 0.2}]
    return s


def _row(setting, strategy, k):
    base = 0.1 * (1 + STRATEGIES.index(strategy)) + 0.01 * k
    iou = {"vehicle": base, "drivable": 0.5 + base / 2, "lane": base / 3}
    cvt = {c: v + 0.001 for c, v in iou.items()}
    if strategy == "ego":
        return {"setting": setting, "strategy": strategy, "payload": None, "iou_opv2v": iou, "iou_cvt": cvt,
                "mean_iou": sum(iou.values()) / 3, "bytes_per_frame": None, "codec": None,
                "codecs": {}, "delivered": 0, "late": 0, "lost": 0, "out_of_range": 0, "not_sent": 0}
    return {"setting": setting, "strategy": strategy, "payload": "confidence", "iou_opv2v": iou, "iou_cvt": cvt,
            "mean_iou": sum(iou.values()) / 3, "bytes_per_frame": 1000.0 * (k + 1),
            "codec": "u8+sparse", "codecs": {"u8+sparse": 30, "u4": 10},
            "delivered": 110 - k, "late": 3, "lost": 7 + k, "out_of_range": 1, "not_sent": 0}


def make_results(bandwidth_only=False):
    """A results.json document as a run writes it."""
    settings = _settings(bandwidth_only)
    rows = [_row(s["id"], strat, k) for k, s in enumerate(settings) for strat in STRATEGIES]
    # some missing values: null IoUs, a null mean
    rows[4]["iou_opv2v"]["lane"] = None
    rows[5]["iou_opv2v"]["vehicle"] = None
    rows[5]["mean_iou"] = None
    return {
        "scenario": "intersection", "scenario_file": "scenarios/intersection.yaml", "seed": 0,
        "frames": 40, "frames_done": 40, "complete": True, "stopped": None, "frame_rate": 10,
        "ego": 3, "ego_slot": 0, "cavs": [3, 5, 7, 9], "every_ego": False,
        "checkpoint": "weights/tvb.pt", "samples": 30, "payload": "confidence",
        "settings": settings, "results": rows,
        "bus": {"messages": 480, "bytes": 123456, "malformed": 0, "malformed_by_reason": {},
                "authenticated": True, "latency_ms": {"mean": 1.2, "p50": 1.0, "p95": 2.5}},
        "faults": [{"slot": 2, "vehicle": 7, "frame": 12, "event": "lost"}],
        "pictures": ["pictures/frame_0010.png"],
        "timing": {"render_ms": 30.1, "model_ms": 120.0, "encode_ms": 5.0, "bus_ms": 1.0,
                   "fuse_ms": 8.0, "score_ms": 2.0},
        "fusion_cost": {"ego": {"ms": 0.5, "calls": 1.0}, "baf": {"ms": 7.5, "calls": 3.25}},
        "wall_clock": {"seconds": 123.4, "frames_per_s": 0.32},
    }


def make_run(bandwidth_only=False) -> RunResults:
    return RunResults.from_json(make_results(bandwidth_only))


def _close(text, value):
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return text == ""
    return math.isclose(float(text), value)


def test_csv_has_one_row_per_setting_and_strategy(tmp_path):
    results = make_results()
    paths = write_report(RunResults.from_json(results), tmp_path)
    with open(paths["results.csv"], newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(results["results"]) == 7 * len(STRATEGIES)
    assert {(r["setting"], r["strategy"]) for r in rows} == {
        (s["id"], st) for s in results["settings"] for st in STRATEGIES}
    settings = {s["id"]: s for s in results["settings"]}
    for got, want in zip(rows, results["results"]):
        s = settings[want["setting"]]
        assert got["sweep"] == s["sweep"]
        assert _close(got["bandwidth_mbps"], s["bandwidth_mbps"])
        assert _close(got["latency_ms"], s["latency_ms"]) and _close(got["loss"], s["loss"])
        for c in CLASSES:
            assert _close(got[f"iou_opv2v_{c}"], want["iou_opv2v"][c])
            assert _close(got[f"iou_cvt_{c}"], want["iou_cvt"][c])
        assert _close(got["mean_iou"], want["mean_iou"])
        assert _close(got["bytes_per_frame"], want["bytes_per_frame"])
        assert got["codec"] == (want["codec"] or "")
        for k in ("delivered", "late", "lost"):
            assert int(got[k]) == want[k]
    assert rows[4]["iou_opv2v_lane"] == "" and rows[5]["iou_opv2v_vehicle"] == ""


def test_markdown_tables_faults_and_links(tmp_path):
    paths = write_report(make_run(), tmp_path)
    md = paths["report.md"].read_text()
    assert "intersection" in md and "weights/tvb.pt" in md and "123.4" in md
    header = next(line for line in md.splitlines()
                  if line.startswith("| strategy") and "Mbps" in line)
    for level in ("1 Mbps", "10 Mbps", "unlimited"):
        assert level in header
    for strat in STRATEGIES:
        assert f"| {strat} |" in md
    assert "## Latency sweep" in md and "## Loss sweep" in md and "100 ms" in md
    assert "vehicle 7 lost at frame 12" in md
    assert "p95 2.50 ms" in md and "How to read this" in md and "96-byte header" in md
    assert "(pictures/frame_0010.png)" in md
    assert "| baf | 7.5 | 3.2 |" in md or "| baf | 7.5 | 3.3 |" in md   # the fuse stage by strategy
    embedded = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert sorted(embedded) == sorted(f"plots/{n}" for n in (
        "iou_vs_bandwidth.png", "iou_vs_latency.png", "iou_vs_loss.png", "bytes_vs_bandwidth.png"))
    for rel in embedded:
        assert (tmp_path / rel).is_file()


def test_plots_are_valid_images(tmp_path):
    paths = write_report(make_run(), tmp_path)
    names = {"iou_vs_bandwidth.png", "iou_vs_latency.png", "iou_vs_loss.png",
             "bytes_vs_bandwidth.png"}
    assert names <= set(paths)
    for name in names:
        img = cv2.imread(str(paths[name]))
        assert img is not None, name
        h, w = img.shape[:2]
        assert 200 <= h <= 3000 and 300 <= w <= 5000, (name, img.shape)


def test_bandwidth_only_makes_no_latency_or_loss_plots(tmp_path):
    # a previous full report in the same folder: its latency/loss plots must not linger
    write_report(make_run(), tmp_path)
    paths = write_report(make_run(bandwidth_only=True), tmp_path)
    assert "iou_vs_bandwidth.png" in paths and "bytes_vs_bandwidth.png" in paths
    assert "iou_vs_latency.png" not in paths and "iou_vs_loss.png" not in paths
    assert not (tmp_path / "plots" / "iou_vs_latency.png").exists()
    md = paths["report.md"].read_text()
    assert "Latency sweep" not in md and "iou_vs_latency" not in md


def test_sparse_results_do_not_break(tmp_path):
    # one setting, one strategy with every IoU undefined, nothing measured, no faults, no pictures
    doc = make_results(bandwidth_only=True)
    doc["settings"] = doc["settings"][-1:]
    doc["results"] = [{**_row("bwinf", "ego", 0), "iou_opv2v": dict.fromkeys(CLASSES), "mean_iou": None}]
    doc.update(faults=[], pictures=[], timing={}, fusion_cost={}, ego=None, cavs=[], complete=False, frames_done=0)
    doc["bus"]["latency_ms"] = {"mean": None, "p50": None, "p95": None}
    paths = write_report(RunResults.from_json(doc), tmp_path)
    md = paths["report.md"].read_text()
    assert "## Faults" in md and "none" in md and "Not recorded." in md and "Incomplete run" in md
    assert "mean —, p50 —, p95 —" in md and "— / — / —" in md
    assert set(paths) == {"results.csv", "report.md"}


def test_write_json_deterministic_and_nan_to_null(tmp_path):
    results = make_results()
    results["bus"]["latency_ms"]["p95"] = float("nan")
    results["results"][5]["iou_opv2v"]["vehicle"] = float("inf")
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    write_json(results, a)
    write_json(copy.deepcopy(results), b)
    assert a.read_bytes() == b.read_bytes()
    loaded = json.loads(a.read_text())
    assert loaded["bus"]["latency_ms"]["p95"] is None
    assert loaded["results"][5]["iou_opv2v"]["vehicle"] is None
    assert loaded["results"][0]["iou_opv2v"]["vehicle"] == results["results"][0]["iou_opv2v"]["vehicle"]
    assert "NaN" not in a.read_text()
    # key order of the input does not matter
    shuffled = dict(reversed(list(results.items())))
    write_json(shuffled, b)
    assert a.read_bytes() == b.read_bytes()
    with pytest.raises(TypeError):
        write_json({"x": object()}, tmp_path / "c.json")


def test_results_round_trip_through_results_json(tmp_path):
    run = make_run()
    path = run.write(tmp_path / "results.json")
    assert RunResults.load(path) == run
    assert json.loads(path.read_text()) == make_results()    # every key and value the document had
    again = RunResults.load(path).write(tmp_path / "again.json")
    assert again.read_bytes() == path.read_bytes()


@pytest.mark.parametrize("breakage, message", [
    (lambda d: d["bus"]["latency_ms"].pop("p95"), r"bus\.latency_ms\.p95: missing"),
    (lambda d: d.pop("frames_done"), r"frames_done: missing"),
    (lambda d: d["results"][3].update(delivered="24"), r"results\[3\]\.delivered: expected an integer, got '24'"),
    (lambda d: d["results"][0]["iou_cvt"].update(lane="high"), r"results\[0\]\.iou_cvt\.lane: expected a number"),
    (lambda d: d.update(complete=1), r"complete: expected true or false, got 1"),
    (lambda d: d["settings"][1].update(sweep="jitter"), r"settings\[1\]\.sweep: expected one of"),
    (lambda d: d.update(cavs={"a": 1}), r"cavs: expected a list, got an object"),
    (lambda d: d["faults"][0].update(colour="red"), r"faults\[0\]\.colour: unknown key"),
    (lambda d: d["results"][2].update(setting="bw=9"), r"results\[2\]\.setting: 'bw=9' is not the id"),
])
def test_a_broken_results_json_names_the_file_and_the_field(tmp_path, breakage, message):
    doc = make_results()
    breakage(doc)
    path = tmp_path / "results.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ResultsError, match=re.escape(str(path)) + ": " + message):
        RunResults.load(path)


def test_a_results_file_that_is_not_json_or_absent_is_named(tmp_path):
    path = tmp_path / "results.json"
    with pytest.raises(ResultsError, match="results.json: no such file"):
        RunResults.load(path)
    path.write_text('{"scenario": ')
    with pytest.raises(ResultsError, match="results.json: not a results file"):
        RunResults.load(path)
    path.write_text("[]")
    with pytest.raises(ResultsError, match="results.json: top level: expected an object"):
        RunResults.load(path)
