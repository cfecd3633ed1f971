"""Checkpoints made ready for scoring, and the pictures of their predictions: what `coperc eval`
and `coperc bench coop` do around `evaluate` and `run_coop_bench`.

Every checkpoint that is readable but unfit for its job (another kind, grid, fusion or encoder
than the job needs) is a `ScoringError` naming the file and, where the command line gave it, the
option.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from coperc.data.memory import SplitInMemory
from coperc.errors import CopercError
from coperc.eval.coop_bench import BenchModels
from coperc.eval.evaluate import bev_panel, predict
from coperc.eval.pictures import save_png
from coperc.models.baf import CandidateMean
from coperc.models.checkpoint import Checkpoint, load, load_cooperative, shipped_coop_checkpoint
from coperc.models.coop import CooperativeTVB
from coperc.models.feature_fusion import KNOWN_FEATURE_FUSIONS
from coperc.models.tvb import TVB


class ScoringError(CopercError, ValueError):
    """A checkpoint does not fit what it is scored on or with; the message names the file."""


def require_grid(loaded: Checkpoint, path: str | Path, split: SplitInMemory, split_name: str) -> None:
    """The checkpoint at `path` must predict the BEV grid of `split` (named `split_name`)."""
    grid = tuple(split.bev.shape[-2:])
    if grid != (loaded.config.bev_height, loaded.config.bev_width):
        raise ScoringError(f"{path}: predicts {loaded.config.bev_height}x{loaded.config.bev_width} BEV cells, "
                           f"{split_name} has {grid[0]}x{grid[1]}")


def use_candidate_mean(model: TVB) -> None:
    """The BAF ablation: `model` fuses its candidates by their plain mean instead of its BAF."""
    model.fusion = CandidateMean()


def trivial_all_road_iou(split: SplitInMemory) -> dict[str, float]:
    """The drivable IoU of predicting "road everywhere", per frame (OPV2V-style, averaged) and
    accumulated over the split (CVT-style): the road fraction, the bar a model must clear."""
    drivable = split.bev[:, 1].flatten(1).float().mean(1)
    return {"opv2v": float(drivable.mean()), "cvt": float(split.bev[:, 1].float().mean())}


def write_bev_pictures(models: Sequence[Checkpoint], split: SplitInMemory, out: str | Path, count: int, *,
                       samples: int | None, seed: int, device: str) -> int:
    """Draw `count` samples of `split`, evenly spaced, as OUT/<sample name>.png: the ground truth
    beside each model's prediction (the last model first; a TVB's first candidates, fused map and
    uncertainty). Returns how many were drawn."""
    generator = torch.Generator(device=device).manual_seed(seed)
    picks = torch.linspace(0, len(split) - 1, min(count, len(split))).round().long()
    for index in picks.tolist():
        batch = split.batch(torch.tensor([index]), device)
        panels, uncertainty = [], None
        for loaded in reversed(models):  # the baseline first, as in the paper's figures
            pred = predict(loaded.model, batch, samples, generator)
            if loaded.kind == "tvb":
                panels += [(f"TVB candidate {n}", pred["candidates"][0, n].cpu().numpy())
                           for n in range(min(3, pred["candidates"].shape[1]))]
                uncertainty = pred["uncertainty"][0].cpu().numpy()
            panels.append((f"{loaded.kind.upper()} fused" if loaded.kind == "tvb" else "CVT",
                           pred["fused"][0].cpu().numpy()))
        name = split.names[index].replace("/", "_")
        save_png(Path(out) / f"{name}.png", bev_panel(batch["bev"][0].cpu().numpy(), panels, uncertainty))
    return len(picks)


def shipped_coop_checkpoints() -> list[tuple[str, Path]]:
    """(fusion, path) of every cooperative TVB shipped in coperc/weights (coop-<fusion>.pt)."""
    return [(name, shipped_coop_checkpoint(name)) for name in KNOWN_FEATURE_FUSIONS
            if shipped_coop_checkpoint(name).is_file()]


def load_bench_models(tvb_path: str | Path, cvt_path: str | Path | None,
                      coop: Sequence[tuple[str, Path]]) -> BenchModels:
    """The models `coperc bench coop` scores: the TVB of --tvb, the CVT of --cvt (None: no CVT row)
    and, per (row, path) of --coop, a cooperative TVB whose fusion is the row's (`name` of
    `name:tag`) and whose encoder is the TVB's; its label is the path."""
    tvb = load(tvb_path)
    cvt = None if cvt_path is None else load(cvt_path)
    if tvb.kind != "tvb" or (cvt is not None and cvt.kind != "cvt"):
        raise ScoringError(f"--tvb must hold a tvb model (got {tvb.kind}) and --cvt a cvt model")
    rows: dict[str, list[tuple[str, CooperativeTVB]]] = {}
    for row, path in coop:
        model = load_cooperative(path, row.partition(":")[0], tvb.model, f"--tvb {tvb_path}")
        rows.setdefault(row, []).append((str(path), model))
    return BenchModels(tvb.model, None if cvt is None else cvt.model, rows)
