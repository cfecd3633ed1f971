"""Weight averaging ("model soup"): the mean of checkpoints trained from one start.

Two runs of one stage that differ only in their seed (batch order, latent draws) end in nearby
weights of one basin. Their mean is a model of its own, usually at least as good as the better
run on held-out data (Wortsman et al. 2022, "Model soups"), at no training cost; docs/model-card.md
measures it for TVB. Runs from different starts do not average into a working model, so the
checkpoints must share kind, config and cooperative fusion, and a cooperative checkpoint's frozen
parts must come from one base file.

Floating-point weights and buffers (BatchNorm's running statistics among them) are averaged in
float64 and stored in their own dtype; integer buffers (BatchNorm's step counter) are the first
checkpoint's.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from coperc.models import checkpoint
from coperc.models.checkpoint import Checkpoint, CheckpointError


def average_state(states: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The element-wise mean of state dicts with the same keys and shapes (integers: the first's)."""
    first = states[0]
    out = {}
    for key, value in first.items():
        if value.is_floating_point():
            total = sum(state[key].double() for state in states)
            out[key] = (total / len(states)).to(value.dtype)
        else:
            out[key] = value.clone()
    return out


def average_checkpoints(paths: Sequence[str | Path], out: str | Path) -> Checkpoint:
    """Write to `out` the mean of the checkpoints `paths` (at least two) and return it loaded.

    Raises CheckpointError naming the file that does not match the first one (kind, config,
    fusion or frozen base), or that cannot be read.
    """
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise CheckpointError(f"averaging needs at least two checkpoints, got {len(paths)}")
    if Path(out).resolve() in {p.resolve() for p in paths}:
        raise CheckpointError(f"{out}: the output would overwrite one of the checkpoints it averages")
    loaded = [checkpoint.load(p) for p in paths]
    first = loaded[0]
    base = first.extra.get("base")
    for path, other in zip(paths[1:], loaded[1:]):
        differs = [what for what, mine, theirs in (
            ("kind", first.kind, other.kind), ("model config", first.config, other.config),
            ("fusion", first.extra.get("fusion"), other.extra.get("fusion")),
            ("frozen base", _base_identity(base), _base_identity(other.extra.get("base"))))
            if mine != theirs]
        if differs:
            raise CheckpointError(f"{path} does not match {paths[0]} in its {' and '.join(differs)}; only "
                                  f"checkpoints of one model trained from one start average into a model")
    model = first.model
    model.load_state_dict(average_state([c.model.state_dict() for c in loaded]))
    extra = {"averaged_from": [{"path": str(p), "sha256": checkpoint.file_sha256(p)} for p in paths]}
    frozen = {}
    if base is not None:
        frozen = {"frozen_from": checkpoint.base_file(paths[0], base), "frozen": list(base["parts"])}
    checkpoint.save(out, model, first.config, extra, **frozen)
    return checkpoint.load(out)


def _base_identity(base: dict | None) -> tuple | None:
    """What makes two frozen bases the same: the file's contents and the parts taken from it."""
    return None if base is None else (base["sha256"], tuple(base["parts"]))
