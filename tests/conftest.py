"""Fixtures shared by several test files: a tiny generated dataset and a model config that fits it."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from coperc.cli import main

ROOT = Path(__file__).resolve().parents[1]

# A TVB small enough to train for a few steps in a test, on the tiny dataset's 32x32 grid of 2 m.
TINY_MODEL = {"bev_height": 32, "bev_width": 32, "bev_resolution": 2.0, "backbone_widths": [8, 8, 16, 16],
              "embed_dim": 16, "heads": 2, "latent_channels": [8, 8, 8], "decoder_channels": [8, 8],
              "head_channels": 8}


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
