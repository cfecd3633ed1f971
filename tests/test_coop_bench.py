"""`coperc bench coop` (coperc.eval.coop_bench) on the tiny dataset with tiny untrained models."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from coperc.cli import main
from coperc.eval.coop_bench import BenchModels, LinkCondition, format_markdown, plot_bytes, run_coop_bench
from coperc.models import PRESETS, CooperativeTVB, build_model, save
from tests.conftest import TINY_MODEL

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def models() -> BenchModels:
    tiny = {k: tuple(v) if isinstance(v, list) else v for k, v in TINY_MODEL.items()}
    torch.manual_seed(0)
    tvb = build_model("tvb", dataclasses.replace(PRESETS["tvb"], **tiny)).eval()
    cvt = build_model("cvt", dataclasses.replace(PRESETS["cvt"], **{**tiny, "decoder_channels": (8, 8, 8)})).eval()
    coop = {name: [(name, CooperativeTVB.from_tvb(tvb, name).eval())] for name in ("fcooper", "attfuse")}
    return BenchModels(tvb, cvt, coop)


def _by(result):
    return {(r["condition"], r["budget_bytes"], r["strategy"]): r for r in result["rows"]}


def test_every_strategy_under_each_link_and_budget(tiny_data, models):
    conditions = [LinkCondition("perfect"), LinkCondition("late", latency_ms=100.0, loss=0.0)]
    result = run_coop_bench(tiny_data, models, split="train", samples=2, budgets=(None, 2000, 300),
                            conditions=conditions, comm_range_m=100.0)
    by = _by(result)
    strategies = {"cvt", "ego", "mean", "max", "baf", "attention", "fcooper", "attfuse"}
    assert {s for (c, b, s) in by if c == "perfect" and b is None} == strategies
    assert {s for (c, b, s) in by if c == "late"} == strategies - {"cvt"}     # CVT does not depend on the link
    assert {b for (c, b, s) in by if c == "perfect" and s == "attfuse"} == {None, 2000, 300}
    for (c, b, s), row in by.items():
        if b is not None and row["payload"]:   # never more than the budget on the wire
            assert row["bytes_per_message"] <= b and 0.0 <= row["messages_sent"] <= 1.0
        assert all(v is None or 0.0 <= v <= 1.0 for v in row["iou_opv2v"].values())
    assert by[("perfect", None, "fcooper")]["payload"] == "features"
    assert by[("perfect", None, "max")]["payload"] == "confidence" and by[("perfect", None, "ego")]["payload"] is None
    meta = {c["name"]: c for c in result["meta"]["conditions"]}
    # two frames of two CAVs: both CAVs' groups have a peer now; 100 ms late only at the second frame
    assert meta["perfect"]["peers_per_group"] == 1.0 and meta["perfect"]["peer_age_ms"] == 0.0
    assert meta["late"]["peers_per_group"] == 0.5 and meta["late"]["peer_age_ms"] == 100.0
    text = format_markdown(result)
    assert "#### perfect" in text and "| F-Cooper |" in text and "against the byte budget" in text


def test_with_every_message_lost_every_strategy_is_the_ego_alone(tiny_data, models, tmp_path):
    conditions = [LinkCondition("perfect"), LinkCondition("lost", loss=1.0)]
    result = run_coop_bench(tiny_data, models, split="train", samples=2, budgets=(None,), conditions=conditions,
                            comm_range_m=100.0)
    by = _by(result)
    ego = by[("lost", None, "ego")]
    def ious(row: dict) -> list[float]:  # None (a class neither predicted nor present) as NaN, compared equal
        return [np.nan if row["iou_cvt"][c] is None else row["iou_cvt"][c] for c in ego["iou_cvt"]]

    for name in ("mean", "max", "baf", "attention", "fcooper", "attfuse"):
        np.testing.assert_allclose(ious(by[("lost", None, name)]), ious(ego), atol=1e-6, err_msg=name)
    assert {c["name"]: c["peers_per_group"] for c in result["meta"]["conditions"]} == {"perfect": 1.0, "lost": 0.0}
    plot_bytes(result, tmp_path / "bytes.png")
    assert (tmp_path / "bytes.png").stat().st_size > 1000


def test_cli_errors_are_clear(tiny_data, models, tmp_path, capsys):
    assert main(["bench", "coop", "--data", str(tiny_data), "--coop", "telepathy=x.pt"]) == 2
    assert "--coop 'telepathy=x.pt': expected NAME=CHECKPOINT" in capsys.readouterr().err
    assert main(["bench", "coop", "--data", str(tiny_data), "--coop", f"attfuse={tmp_path / 'none.pt'}"]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert main(["bench", "coop", "--data", str(tiny_data), "--loss", "1.5"]) == 2
    assert "--loss must be in [0, 1)" in capsys.readouterr().err

    tvb, cvt = tmp_path / "tvb.pt", tmp_path / "cvt.pt"
    save(tvb, models.tvb, models.tvb.config)
    save(cvt, models.cvt, models.cvt.config)
    coop = tmp_path / "fcooper.pt"
    model = models.coop["fcooper"][0][1]
    save(coop, model, model.config)
    out = tmp_path / "bench.json"
    assert main(["bench", "coop", "--data", str(tiny_data), "--split", "test", "--tvb", str(tvb), "--cvt", str(cvt),
                 "--coop", f"fcooper={coop}", "--samples", "2", "--budgets", "500", "--threads", "1",
                 "--json", str(out), "--plot", str(tmp_path / "b.png")]) == 0
    result = json.loads(out.read_text())
    assert result["meta"]["checkpoints"]["coop"] == {"fcooper": [str(coop)]}
    assert "No fusion (CVT)" in capsys.readouterr().out

    torch.manual_seed(5)   # a cooperative TVB over another encoder cannot read --tvb's features
    stranger = CooperativeTVB.from_config(models.tvb.config, "attfuse")
    save(tmp_path / "stranger.pt", stranger, stranger.config)
    assert main(["bench", "coop", "--data", str(tiny_data), "--tvb", str(tvb), "--cvt", "none",
                 "--coop", f"attfuse={tmp_path / 'stranger.pt'}"]) == 2
    assert f"'attfuse' was trained on the features of another encoder than --tvb {tvb}'s" in capsys.readouterr().err
    assert main(["bench", "coop", "--data", str(tiny_data), "--tvb", str(tvb), "--cvt", "none",
                 "--coop", f"attfuse={coop}"]) == 2
    assert f"{coop}: fusion 'attfuse' needs a coop_tvb checkpoint with that fusion, this one holds coop_tvb (fcooper)" \
        in capsys.readouterr().err
