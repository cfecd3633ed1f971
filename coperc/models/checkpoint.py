"""Checkpoints as plain dicts: {"format", "kind", "config", "state_dict", "extra"}.

Files are written with torch.save and read with torch.load(weights_only=True), so only tensors and
plain containers come back: nothing is unpickled into code. Every failure is a CheckpointError
whose message names the file and, for a config that does not fit the weights, the keys.

A "coop_tvb" model (CooperativeTVB) is more than its ModelConfig: `save` adds its feature fusion
to the extras as `extra["fusion"] = {"name": ..., "kwargs": {...}}` and `load` rebuilds it from
there (a coop_tvb file without a known fusion name is a CheckpointError).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from coperc.models.config import ModelConfig
from coperc.models.coop import CooperativeTVB
from coperc.models.cvt import CVT
from coperc.models.tvb import TVB

FORMAT = 1
Model = TVB | CVT | CooperativeTVB
MODELS: dict[str, type[TVB] | type[CVT] | type[CooperativeTVB]] = {
    "tvb": TVB, "cvt": CVT, "coop_tvb": CooperativeTVB}


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable, or does not fit its own config."""


@dataclass
class Checkpoint:
    """What `load` returns: the built model (in eval mode), its config, kind and the saved extras."""

    model: Model
    config: ModelConfig
    kind: str
    extra: dict[str, Any]


def build_model(kind: str, config: ModelConfig, fusion: str | dict[str, Any] | None = None) -> Model:
    """The model of `kind` ("tvb", "cvt" or "coop_tvb") a config describes.

    fusion: for "coop_tvb" only (and required there), the feature fusion's name or
    {"name": ..., "kwargs": {...}}; ValueError when it is missing or unknown.
    """
    if kind not in MODELS:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {sorted(MODELS)}")
    if kind == CooperativeTVB.kind:
        return CooperativeTVB.from_config(config, fusion)
    if fusion is not None:
        raise ValueError(f"a {kind} model has no feature fusion (got {fusion!r}); use kind 'coop_tvb'")
    return MODELS[kind].from_config(config)


def save(path: str | Path, model: Model, config: ModelConfig, extra: dict[str, Any] | None = None) -> None:
    """Write model weights with their config. `extra` (step, metrics...) must hold plain types and tensors;
    for a coop_tvb model, extra["fusion"] is set to the model's fusion spec."""
    if config != model.config:
        raise CheckpointError(f"{path}: the config passed to save() is not the model's own config")
    extra = dict(extra or {})
    if isinstance(model, CooperativeTVB):
        if "fusion" in extra and extra["fusion"] != model.fusion_spec():
            raise CheckpointError(f"{path}: extra['fusion'] is reserved for the model's own fusion "
                                  f"{model.fusion_spec()!r}, got {extra['fusion']!r}")
        extra["fusion"] = model.fusion_spec()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": FORMAT, "kind": model.kind, "config": config.to_dict(),
                "state_dict": model.state_dict(), "extra": extra}, path)


def _check_fit(path: Path, model: nn.Module, state: dict[str, torch.Tensor]) -> None:
    expected = model.state_dict()
    problems = []
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [f"{k}: file {tuple(state[k].shape)} vs config {tuple(v.shape)}"
              for k, v in expected.items() if k in state and state[k].shape != v.shape]
    if missing:
        problems.append(f"missing keys {missing}")
    if unexpected:
        problems.append(f"unexpected keys {unexpected}")
    if shapes:
        problems.append("shape mismatches " + "; ".join(shapes))
    if problems:
        raise CheckpointError(f"{path}: weights do not match the stored config: " + " | ".join(problems))


def load(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint written by `save` and rebuild its model in eval mode."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # a corrupt or foreign file: say which one
        raise CheckpointError(f"{path}: not a readable checkpoint ({err})") from err
    if not isinstance(data, dict) or not {"kind", "config", "state_dict"} <= set(data):
        raise CheckpointError(f"{path}: not a coperc checkpoint (needs kind, config, state_dict)")
    if data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {data.get('format')!r}, this code reads {FORMAT}")
    extra = data.get("extra") or {}
    if not isinstance(extra, dict):
        raise CheckpointError(f"{path}: extra must be a dict, got {type(extra).__name__}")
    try:
        config = ModelConfig.from_dict(data["config"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: bad stored config: {err}") from err
    try:
        model = build_model(data["kind"], config, extra.get("fusion") if data["kind"] == CooperativeTVB.kind else None)
    except (TypeError, ValueError) as err:
        where = " (extra['fusion'])" if data["kind"] == CooperativeTVB.kind else ""
        raise CheckpointError(f"{path}: cannot rebuild its {data['kind']!r} model{where}: {err}") from err
    _check_fit(path, model, data["state_dict"])
    model.load_state_dict(data["state_dict"])
    return Checkpoint(model.eval(), config, data["kind"], extra)
