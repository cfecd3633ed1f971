"""`coperc train` and `coperc eval` on a tiny generated dataset: files, resume, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from coperc.cli import main
from coperc.models.checkpoint import build_model, load
from coperc.train import TrainConfigError, init_weights, learning_rate, load_train_config

ROOT = Path(__file__).resolve().parents[1]
def _config(tmp_path: Path, model: dict, **overrides) -> Path:
    doc = {"kind": "tvb", "preset": "tvb", "model": model, "steps": 3, "batch_size": 2,
           "val_every": 2, "warmup_steps": 1, "threads": 1, **overrides}
    path = tmp_path / "train.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_train_writes_logs_checkpoints_and_resumes(tiny_data, tiny_model, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--config", str(_config(tmp_path, tiny_model)), "--data", str(tiny_data), "--out", str(out)]) == 0
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["split"] == "validate"] == [2, 3]
    assert cv2.imread(str(out / "curves.png")) is not None
    best = load(out / "best.pt")
    assert best.kind == "tvb" and best.config.bev_height == 32 and "optimizer" not in best.extra
    assert load(out / "last.pt").extra["step"] == 3

    longer = _config(tmp_path, tiny_model, steps=5)
    assert main(["train", "--config", str(longer), "--data", str(tiny_data), "--out", str(out), "--resume"]) == 0
    assert load(out / "last.pt").extra["step"] == 5
    steps = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert steps[-1] == 5 and 3 in steps  # the log goes on, it does not restart

    report = tmp_path / "eval.json"
    pictures = tmp_path / "pictures"
    assert main(["eval", str(out / "best.pt"), "--data", str(tiny_data), "--samples", "3", "--json", str(report),
                 "--pictures", str(pictures), "--pictures-count", "1"]) == 0
    figures = json.loads(report.read_text())["models"][str(out / "best.pt")]
    assert set(figures["iou_opv2v"]) == {"vehicle", "drivable", "lane", "vehicle_visible"} and 0.0 <= figures["ece"] <= 1.0
    assert "ged2" in figures
    curve = figures["by_threshold"]
    at_half = curve["thresholds"].index(0.5)
    assert curve["iou_cvt"]["drivable"][at_half] == pytest.approx(figures["iou_cvt"]["drivable"])
    assert "accumulated IoU at its best threshold: " in capsys.readouterr().out
    # The test split is one episode, so its one weather's figures are the split's.
    (weather, part), = figures["by_weather"].items()
    assert weather.split(", ")[0] in ("day", "dusk", "night") and weather.split(", ")[1] in ("dry", "rain")
    assert part["frames"] == figures["frames"] and part["iou_opv2v"] == pytest.approx(figures["iou_opv2v"], nan_ok=True)
    # ... and one scenario, named by its folders
    (scenario, part), = figures["by_scenario"].items()
    assert all(name.startswith(f"{scenario}_seed") for name in figures["per_frame"]["names"])
    assert part["frames"] == figures["frames"] and part["ece"] == pytest.approx(figures["ece"])
    assert len(list(pictures.glob("*.png"))) == 1
    # per frame: a name and (tp, fp, fn) per class, summing to the accumulated figures
    counts = np.array(figures["per_frame"]["counts"])
    assert counts.shape == (figures["frames"], 3, 3) and len(set(figures["per_frame"]["names"])) == figures["frames"]
    tp, fp, fn = counts.sum(0)[1]
    assert tp / (tp + fp + fn) == pytest.approx(figures["iou_cvt"]["drivable"])
    # a model compared with itself, frame by frame: no difference, exactly
    compared = tmp_path / "compare.json"
    assert main(["compare", str(report), str(report), "--json", str(compared)]) == 0
    drivable = json.loads(compared.read_text())["opv2v"]["drivable"]
    assert drivable == {"difference": 0.0, "ci95": [0.0, 0.0], "verdict": "no difference"}

    # The BAF-versus-mean ablation at inference: same weights, candidates averaged.
    mean_report = tmp_path / "eval-mean.json"
    assert main(["eval", str(out / "best.pt"), "--data", str(tiny_data), "--samples", "3", "--fuse", "mean",
                 "--json", str(mean_report)]) == 0
    assert json.loads(mean_report.read_text())["fuse"] == "mean"


def test_resume_with_another_model_is_refused(tiny_data, tiny_model, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--config", str(_config(tmp_path, tiny_model, steps=1, val_every=1)), "--data", str(tiny_data),
                 "--out", str(out)]) == 0
    other = _config(tmp_path, {**tiny_model, "latent_dim": 3}, steps=2)
    assert main(["train", "--config", str(other), "--data", str(tiny_data), "--out", str(out), "--resume"]) == 2
    assert "different model" in capsys.readouterr().err


@pytest.mark.parametrize("doc, message", [
    ({"stepz": 3}, "unknown key"),
    ({"steps": "many"}, "steps: expected int"),
    ({"preset": "huge"}, "preset: expected one of"),
    ({"kind": "gan"}, "kind: expected one of"),
    ({"batch_size": 0}, "batch_size: expected at least 1"),
    ({"model": {"flow_steps": 99}}, "model: ModelConfig.flow_steps"),
    ({"lr": True}, "lr: expected float"),
    ({"lr": "1e-4"}, r"lr: expected float, got '1e-4' \(YAML read it as text; write it with a dot"),
    ({"model": {"l2": "1e-6"}}, r"model: ModelConfig.l2: expected float, got '1e-6' \(YAML read it as text"),
    ({"model": {"spatial_latent": 1}}, "model: ModelConfig.spatial_latent: expected bool"),
    ({"fresh": ["wheels"], "init_from": "x.pt"}, "fresh: unknown part"),
    ({"fresh": ["prior"]}, "fresh: .*init_from is needed"),
    ({"fresh": ["prior"], "freeze": ["prior"], "init_from": "x.pt"}, "fresh and freeze both name"),
])
def test_bad_training_configs_name_the_problem(tmp_path, doc, message):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(TrainConfigError, match=message):
        load_train_config(path)


@pytest.mark.parametrize("path", sorted((ROOT / "configs").rglob("*.yaml")), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_shipped_config_loads(path):
    """The configs that the model card's commands name parse and validate (the cooperative ones
    with a fusion, as `coperc train --fusion` gives them)."""
    overrides = {"fusion": "fcooper"} if path.name.startswith("coop") else None
    config = load_train_config(path, overrides)
    assert config.steps >= 1


@pytest.mark.parametrize("name", ["coop.yaml", "coop-augmented.yaml", "tvb-stage21.yaml", "tvb-context8.yaml",
                                  "tvb-global.yaml", "cvt-stage27.yaml", "cvt-stage28.yaml"])
def test_configs_over_the_shipped_weights_fit_them(name):
    """The cooperative TVBs, the next TVB and CVT stages and the context-block and global-layer
    ablations start from the shipped tvb.pt or cvt.pt: their model config must be that checkpoint's
    (an ablation's but for its new part), or `coperc train` refuses its weights (new shipped weights
    need them edited)."""
    overrides = {"fusion": "fcooper"} if name.startswith("coop") else None
    config = load_train_config(ROOT / "configs" / name, overrides)
    assert config.init_from == f"coperc/weights/{config.kind}.pt" and not config.fresh
    model = build_model(config.model_kind, config.model_config(), config.fusion_spec())
    init_weights(model, ROOT / config.init_from)
    started = (model.base if overrides else model).state_dict()
    for key, value in load(ROOT / config.init_from).model.state_dict().items():
        assert torch.equal(started[key], value), key


def test_missing_files_are_clear_errors(tmp_path, capsys):
    assert main(["train", "--config", str(tmp_path / "nope.yaml"), "--data", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "no such training config" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "missing.pt"), "--data", str(tmp_path)]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_learning_rate_warms_up_then_decays():
    config = load_train_config(ROOT / "configs" / "tvb.yaml")
    rates = [learning_rate(config, s) for s in range(config.steps)]
    assert rates[0] < rates[config.warmup_steps - 1] == pytest.approx(config.lr)
    assert rates[-1] == pytest.approx(0.1 * config.lr, rel=0.01)
    assert all(a >= b for a, b in zip(rates[config.warmup_steps:], rates[config.warmup_steps + 1:]))


def test_encoder_from_a_cvt_starts_the_tvb_encoder_with_its_query_resampled(tiny_model, tmp_path):
    import dataclasses

    import torch

    from coperc.models import checkpoint
    from coperc.models.config import PRESETS
    from coperc.train import init_encoder

    tvb_config = dataclasses.replace(PRESETS["tvb"], **{k: tuple(v) if isinstance(v, list) else v
                                                         for k, v in tiny_model.items()})
    cvt_config = dataclasses.replace(tvb_config, query_stride=tvb_config.query_stride * 2,
                                     decoder_channels=(16, *tvb_config.decoder_channels))
    torch.manual_seed(0)
    cvt = checkpoint.build_model("cvt", cvt_config, None)
    checkpoint.save(tmp_path / "cvt.pt", cvt, cvt_config)
    tvb = checkpoint.build_model("tvb", tvb_config, None)
    init_encoder(tvb, tmp_path / "cvt.pt")
    source, target = cvt.encoder.state_dict(), tvb.encoder.state_dict()
    for name, value in source.items():
        if name != "query":
            assert torch.equal(target[name], value), name
    # the query, a (h w, C) grid of embeddings, is the CVT's upsampled 2x: 4x the cells, about
    # the same mean embedding
    h, w = cvt.encoder.query_hw
    assert target["query"].shape == (4 * h * w, source["query"].shape[1])
    assert torch.allclose(target["query"].mean(dim=0), source["query"].mean(dim=0), atol=0.05)
    # an encoder of another shape is a clear error
    wider = checkpoint.build_model("tvb", dataclasses.replace(tvb_config, embed_dim=2 * tvb_config.embed_dim,
                                                              heads=tvb_config.heads), None)
    with pytest.raises(TrainConfigError, match="encoder_from: .*cvt.pt: its encoder does not fit"):
        init_encoder(wider, tmp_path / "cvt.pt")


def test_a_frozen_encoder_run_writes_a_whole_tvb_that_stands_alone(tiny_data, tiny_model, tmp_path):
    import torch

    from coperc.models import checkpoint

    first = tmp_path / "first"
    assert main(["train", "--config", str(_config(tmp_path, tiny_model, steps=1, val_every=1)), "--data",
                 str(tiny_data), "--out", str(first)]) == 0
    start = tmp_path / "start.pt"
    (first / "best.pt").rename(start)
    out = tmp_path / "frozen"
    config = _config(tmp_path, tiny_model, steps=2, init_from=str(start), freeze=["encoder"])
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(out)]) == 0
    stored = torch.load(out / "best.pt", weights_only=True)
    assert "base" not in stored["extra"] and any(k.startswith("encoder.") for k in stored["state_dict"])
    start.unlink()                                  # it needs nothing of the file it started from
    trained = load(out / "best.pt").model
    assert trained.kind == "tvb"
    assert all(torch.equal(a, b) for a, b in zip(trained.encoder.state_dict().values(),
                                                   checkpoint.load(first / "last.pt").model.encoder.state_dict().values()))


def test_fresh_parts_keep_their_own_start_and_the_rest_takes_init_froms(tiny_model, tmp_path):
    """A spatial latent on another block grid changes the prior's and posterior's shapes: those
    parts start fresh while everything else comes from the pooled TVB."""
    import dataclasses

    import torch

    from coperc.models import checkpoint
    from coperc.models.config import PRESETS
    from coperc.train import init_weights

    pooled_config = dataclasses.replace(PRESETS["tvb"], **{k: tuple(v) if isinstance(v, list) else v
                                                           for k, v in tiny_model.items()})
    torch.manual_seed(0)
    pooled = checkpoint.build_model("tvb", pooled_config, None)
    checkpoint.save(tmp_path / "pooled.pt", pooled, pooled_config)
    spatial_config = dataclasses.replace(pooled_config, spatial_latent=True,
                                         latent_channels=(2 * pooled_config.latent_channels[0],))
    torch.manual_seed(1)
    spatial = checkpoint.build_model("tvb", spatial_config, None)
    own = {k: v.clone() for k, v in spatial.state_dict().items()}
    with pytest.raises(TrainConfigError, match="do not fit"):
        init_weights(spatial, tmp_path / "pooled.pt")
    init_weights(spatial, tmp_path / "pooled.pt", fresh=["prior", "posterior"])
    source = pooled.state_dict()
    for name, value in spatial.state_dict().items():
        expected = own[name] if name.startswith(("prior.", "posterior.")) else source[name]
        assert torch.equal(value, expected), name
