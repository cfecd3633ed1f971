"""Checkpoints as plain dicts: {"format", "kind", "config", "state_dict", "extra"}.

Files are written with torch.save and read with torch.load(weights_only=True), so only tensors and
plain containers come back: nothing is unpickled into code. Every failure is a CheckpointError
whose message names the file and, for a config that does not fit the weights, the keys.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from coperc.models.config import ModelConfig
from coperc.models.cvt import CVT
from coperc.models.tvb import TVB

FORMAT = 1
MODELS: dict[str, type[TVB] | type[CVT]] = {"tvb": TVB, "cvt": CVT}


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable, or does not fit its own config."""


@dataclass
class Checkpoint:
    """What `load` returns: the built model (in eval mode), its config, kind and the saved extras."""

    model: TVB | CVT
    config: ModelConfig
    kind: str
    extra: dict[str, Any]


def build_model(kind: str, config: ModelConfig) -> TVB | CVT:
    """The model of `kind` ("tvb" or "cvt") a config describes."""
    if kind not in MODELS:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {sorted(MODELS)}")
    return MODELS[kind].from_config(config)


def save(path: str | Path, model: TVB | CVT, config: ModelConfig, extra: dict[str, Any] | None = None) -> None:
    """Write model weights with their config. `extra` (step, metrics...) must hold plain types and tensors."""
    if config != model.config:
        raise CheckpointError(f"{path}: the config passed to save() is not the model's own config")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": FORMAT, "kind": model.kind, "config": config.to_dict(),
                "state_dict": model.state_dict(), "extra": dict(extra or {})}, path)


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
    try:
        config = ModelConfig.from_dict(data["config"])
        model = build_model(data["kind"], config)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: bad stored config: {err}") from err
    _check_fit(path, model, data["state_dict"])
    model.load_state_dict(data["state_dict"])
    return Checkpoint(model.eval(), config, data["kind"], data.get("extra", {}))
