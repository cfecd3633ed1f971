"""Checkpoints as plain dicts: {"format", "kind", "config", "state_dict", "extra"}.

Files are written with torch.save and read with torch.load(weights_only=True), so only tensors and
plain containers come back: nothing is unpickled into code. Every failure is a CheckpointError
whose message names the file and, for a config that does not fit the weights, the keys.

A "coop_tvb" model (CooperativeTVB) is more than its ModelConfig: `save` adds its feature fusion
to the extras as `extra["fusion"] = {"name": ..., "kwargs": {...}}` and `load` rebuilds it from
there (a coop_tvb file without a known fusion name is a CheckpointError).

A checkpoint trained with some TVB parts frozen (`TrainConfig.freeze`) stores only the weights
training changed. `extra["base"] = {"path", "sha256", "parts"}` names the checkpoint the frozen
parts come from: `load` reads them from that file (looked up by the stored path relative to
this checkpoint's folder, then by its file name beside this checkpoint, then by its sha256 among
the checkpoints beside it, so a trained file can be copied next to its base under any name) after
checking its sha256, so a retrained or edited base is an error,
not a silently different model. This keeps each shipped cooperative model to its own few
hundred kB over the one shared `tvb.pt` whose encoder every vehicle runs.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from coperc.errors import CopercError
from coperc.models.config import ModelConfig
from coperc.models.coop import CooperativeTVB, shares_encoder
from coperc.models.cvt import CVT
from coperc.models.tvb import TVB

FORMAT = 1
Model = TVB | CVT | CooperativeTVB
MODELS: dict[str, type[TVB] | type[CVT] | type[CooperativeTVB]] = {
    "tvb": TVB, "cvt": CVT, "coop_tvb": CooperativeTVB}
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"   # the shipped checkpoints (docs/model-card.md)


def shipped_coop_checkpoint(fusion: str) -> Path:
    """Where the shipped cooperative TVB of a feature fusion lives: coperc/weights/coop-<fusion>.pt."""
    return WEIGHTS_DIR / f"coop-{fusion}.pt"


TVB_PARTS = ("encoder", "prior", "posterior", "flow", "decoder", "head", "fusion")


class CheckpointError(CopercError, RuntimeError):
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


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def tvb_part(model: nn.Module, part: str) -> nn.Module:
    """The TVB part `part` (encoder, prior, posterior, flow, decoder, head, fusion) of a TVB or CooperativeTVB."""
    tvb = model.base if isinstance(model, CooperativeTVB) else model
    if not isinstance(tvb, TVB) or part not in TVB_PARTS:
        raise ValueError(f"{part!r} is not a part of a TVB; parts: {', '.join(TVB_PARTS)}")
    return getattr(tvb, part)


def part_prefix(model: nn.Module, part: str) -> str:
    """The state-dict prefix of TVB part `part` in `model` (a TVB or a CooperativeTVB)."""
    return f"base.{part}." if isinstance(model, CooperativeTVB) else f"{part}."


def save(path: str | Path, model: Model, config: ModelConfig, extra: dict[str, Any] | None = None, *,
         frozen_from: str | Path | None = None, frozen: Sequence[str] = ()) -> None:
    """Write model weights with their config. `extra` (step, metrics...) must hold plain types and tensors;
    for a coop_tvb model, extra["fusion"] is set to the model's fusion spec.

    frozen, frozen_from: TVB parts left as they are in the checkpoint `frozen_from`; their weights
    are not written, extra["base"] points at that file instead (see the module docstring).
    """
    if config != model.config:
        raise CheckpointError(f"{path}: the config passed to save() is not the model's own config")
    extra = dict(extra or {})
    state = model.state_dict()
    if frozen:
        if frozen_from is None:
            raise CheckpointError(f"{path}: frozen parts {list(frozen)} need the checkpoint they come from")
        prefixes = tuple(part_prefix(model, part) for part in frozen)
        state = {k: v for k, v in state.items() if not k.startswith(prefixes)}
        base = Path(frozen_from)
        extra["base"] = {"path": os.path.relpath(base.resolve(), Path(path).resolve().parent),
                         "sha256": file_sha256(base), "parts": list(frozen)}
    if isinstance(model, CooperativeTVB):
        if "fusion" in extra and extra["fusion"] != model.fusion_spec():
            raise CheckpointError(f"{path}: extra['fusion'] is reserved for the model's own fusion "
                                  f"{model.fusion_spec()!r}, got {extra['fusion']!r}")
        extra["fusion"] = model.fusion_spec()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": FORMAT, "kind": model.kind, "config": config.to_dict(),
                "state_dict": state, "extra": extra}, path)


def _check_fit(path: Path, model: nn.Module, state: dict[str, torch.Tensor], skip: tuple[str, ...] = ()) -> None:
    expected = {k: v for k, v in model.state_dict().items() if not k.startswith(skip)}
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
    frozen: tuple[str, ...] = ()   # state-dict prefixes of the parts that come from the base
    if "base" in extra:
        _load_frozen_parts(path, model, extra["base"], map_location)
        frozen = tuple(part_prefix(model, part) for part in extra["base"]["parts"])
    _check_fit(path, model, data["state_dict"], frozen)
    model.load_state_dict(data["state_dict"], strict=not frozen)
    return Checkpoint(model.eval(), config, data["kind"], extra)


def load_cooperative(path: str | Path, fusion: str, base: TVB, base_name: str) -> CooperativeTVB:
    """The cooperative TVB of checkpoint `path`, checked to hold the feature fusion `fusion` and to
    decode the BEV features of `base`'s encoder (`base_name` says which TVB that is in errors)."""
    loaded = load(path)
    model = loaded.model
    if not isinstance(model, CooperativeTVB) or model.fusion_name != fusion:
        held = f"{loaded.kind} ({model.fusion_name})" if isinstance(model, CooperativeTVB) else loaded.kind
        raise CheckpointError(f"{path}: fusion {fusion!r} needs a coop_tvb checkpoint with that fusion, "
                              f"this one holds {held}")
    if not shares_encoder(model, base):
        raise CheckpointError(f"{path}: {fusion!r} was trained on the features of another encoder than "
                              f"{base_name}'s; train it over that TVB (coperc train --config configs/coop.yaml "
                              f"--fusion {fusion} --init-from TVB.pt)")
    return model


def base_file(path: Path, base: dict[str, Any]) -> Path:
    """The file the frozen parts of checkpoint `path` come from (`extra["base"]` names it): its
    stored path relative to `path`'s folder, else a file of that name beside `path`, else any
    checkpoint beside `path` with the stored sha256 (a base copied in under another name, as a
    trained TVB becomes coperc/weights/tvb.pt)."""
    candidates = [path.parent / base["path"], path.parent / Path(base["path"]).name]
    found = next((c for c in candidates if c.is_file()), None)
    if found is None:
        found = next((c for c in sorted(path.parent.glob("*.pt"))
                      if c != path and file_sha256(c) == base["sha256"]), None)
    if found is None:
        raise CheckpointError(f"{path}: its frozen parts {base['parts']} come from {base['path']} "
                              f"(relative to {path.parent}), which is not there, nor beside it")
    return found


def _load_frozen_parts(path: Path, model: nn.Module, base: Any, map_location: str | torch.device) -> None:
    """Fill the frozen parts of `model` from the base checkpoint `extra["base"]` names."""
    if (not isinstance(base, dict) or not isinstance(base.get("path"), str) or not isinstance(base.get("sha256"), str)
            or not isinstance(base.get("parts"), list) or not all(p in TVB_PARTS for p in base["parts"])):
        raise CheckpointError(f"{path}: extra['base'] must be {{path, sha256, parts (TVB parts)}}, got {base!r}")
    found = base_file(path, base)
    sha256 = file_sha256(found)
    if sha256 != base["sha256"]:
        raise CheckpointError(f"{path}: its frozen parts come from {found}, but that file has changed since "
                              f"(sha256 {sha256[:12]}..., expected {base['sha256'][:12]}...); "
                              f"restore it or retrain")
    source = load(found, map_location).model
    for part in base["parts"]:
        try:
            tvb_part(model, part).load_state_dict(tvb_part(source, part).state_dict())
        except (RuntimeError, ValueError) as err:
            raise CheckpointError(f"{path}: the {part} of its base {found} does not fit its config "
                                  f"({' '.join(str(err).split())[:300]})") from None
