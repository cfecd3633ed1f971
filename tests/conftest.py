"""Fixtures shared by several test files: a tiny generated dataset and a model config that fits it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from coperc.cli import main
from coperc.models import PRESETS, ModelConfig, build_model, save

ROOT = Path(__file__).resolve().parents[1]

# A TVB small enough to train for a few steps in a test, on the tiny dataset's 32x32 grid of 2 m.
TINY_MODEL = {"bev_height": 32, "bev_width": 32, "bev_resolution": 2.0, "backbone_widths": [8, 8, 16, 16],
              "embed_dim": 16, "heads": 2, "latent_channels": [8, 8, 8], "decoder_channels": [8, 8],
              "head_channels": 8}


@pytest.fixture(autouse=True)
def _cache_in_tmp(tmp_path_factory, monkeypatch) -> None:
    """Caches a test writes by default (`coperc train`'s feature cache) go to a temporary folder."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("cache")))


@pytest.fixture
def tiny_model() -> dict:
    """ModelConfig overrides (a fresh dict per test) for the tiny dataset's grid."""
    return dict(TINY_MODEL)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """The intersection with 2 CAVs, 64x48 cameras and a 32x32 grid: 2 train, 1 validate, 1 test frame."""
    root = tmp_path_factory.mktemp("data")
    doc = yaml.safe_load((ROOT / "scenarios" / "intersection.yaml").read_text())
    doc["env"]["config"]["controlled_vehicles"] = 2
    doc["cavs"]["count"] = 2
    doc["cameras"].update(width=64, height=48)
    doc["bev"] = {"cells": 32, "resolution": 2.0}
    scenario = root / "tiny.yaml"
    scenario.write_text(yaml.safe_dump(doc))
    for split, frames in (("train", 2), ("validate", 1), ("test", 1)):
        assert main(["dataset", str(scenario), "--frames", str(frames), "--out", str(root / "ds"),
                     "--split", split]) == 0
    return root / "ds"


@pytest.fixture
def frozen_coop_setup(tiny_model, tmp_path):
    """A cooperative training config with the encoder, prior and posterior frozen, and the TVB it
    starts from: (config path, start checkpoint path, that TVB). Steps and val_every are 3."""
    doc = {"kind": "tvb", "preset": "tvb", "model": tiny_model, "steps": 3, "batch_size": 2, "val_every": 3,
           "warmup_steps": 1, "threads": 1, "val_samples": 2, "comm_range_m": 100.0,
           "freeze": ["encoder", "prior", "posterior"]}
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump(doc))
    start = tmp_path / "single.pt"
    torch.manual_seed(0)
    single = build_model("tvb", ModelConfig.from_dict({**PRESETS["tvb"].to_dict(), **tiny_model}))
    save(start, single, single.config)
    return config, start, single
