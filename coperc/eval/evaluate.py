"""Score a trained TVB or CVT on a dataset split: IoU both ways, calibration, candidate diversity.

`evaluate` runs the model over the split in batches and returns plain numbers (JSON-ready);
`bev_panel` draws what one sample looks like to each model, for `coperc eval --pictures`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from coperc.data.groups import GroupsInMemory
from coperc.data.layout import scenario_of_folder
from coperc.data.memory import SplitInMemory
from coperc.eval.metrics import (ErrorDetector, IoUAccumulator, calibration_histogram, confusion_by_threshold,
                                 ece_from_histogram, generalised_energy_distance)
from coperc.eval.pictures import colour_bev, label
from coperc.models.config import NUM_CLASSES
from coperc.progress import progress
from coperc.sim.bev import CLASS_NAMES

CALIBRATION_BINS = 10
# thresholds of the accumulated precision / recall / IoU curve ("by_threshold"): where a class's
# IoU would peak, and what the fixed 0.5 of OPV2V scoring trades between precision and recall
SWEPT_THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
# what a model reads from a batch: a single agent's cameras, plus the group keys of a cooperative batch
INPUT_KEYS = ("images", "intrinsics", "cam_to_ego")
GROUP_KEYS = ("present", "agent_to_ego", "features")


@dataclass(frozen=True)
class FrameFigures:
    """One frame's contributions to `Scores` (see `Scores.measure`)."""

    counts: np.ndarray                  # (3, 3) confusion counts of the fused map
    visible: np.ndarray | None          # (1, 3) of the vehicle channel against the visible vehicles
    calibration: np.ndarray             # (3, CALIBRATION_BINS)
    ged: float | None                   # GED^2 of the candidates, where they differ
    spread: tuple[np.ndarray, np.ndarray] | None   # (wrong, right) histograms of the spread
    swept: np.ndarray                   # (len(SWEPT_THRESHOLDS), 3, 3) confusion counts of the fused map


@dataclass
class Scores:
    """Accumulates one model's figures over a split."""

    iou: IoUAccumulator = field(default_factory=lambda: IoUAccumulator(NUM_CLASSES))
    # vehicles against the vehicles this CAV's cameras see: what one car alone can get right
    visible: IoUAccumulator = field(default_factory=lambda: IoUAccumulator(1))
    ged: list[float] = field(default_factory=list)
    # per confidence bin: cell count, summed confidence, summed positives (ECE over the whole split)
    calibration: np.ndarray = field(default_factory=lambda: np.zeros((3, CALIBRATION_BINS)))
    # the candidates' per-cell spread (std of their probabilities) against the fused map's errors
    spread: ErrorDetector = field(default_factory=ErrorDetector)
    swept: np.ndarray = field(default_factory=lambda: np.zeros((len(SWEPT_THRESHOLDS), NUM_CLASSES, 3), np.int64))

    def add(self, fused: np.ndarray, candidates: np.ndarray, target: np.ndarray, diversity: bool,
            visibility: np.ndarray | None = None, uncertainty: np.ndarray | None = None) -> None:
        """One frame: fused probabilities (3, H, W), candidate probabilities (N, 3, H, W), target,
        and optionally the (H, W) footprints of the vehicles the CAV sees and the model's (3, H, W)
        uncertainty (the candidates' std, computed here when not given)."""
        self.add_measured(self.measure(fused, candidates, target, diversity, visibility, uncertainty))

    def measure(self, fused: np.ndarray, candidates: np.ndarray, target: np.ndarray, diversity: bool,
                visibility: np.ndarray | None = None, uncertainty: np.ndarray | None = None) -> FrameFigures:
        """What `add` adds for one frame, measured once: several `Scores` (the split's and its
        weather's) can then take the same frame."""
        visible = None if visibility is None else self.visible.measure(fused[:1], target[:1] * visibility[None])
        ged = spread_histograms = None
        if diversity and len(candidates) > 1:
            ged = generalised_energy_distance(candidates >= 0.5, target[None])
            # std of probabilities in [0, 1] is at most 0.5: scaled to [0, 1] for the histogram
            spread = candidates.std(axis=0) if uncertainty is None else uncertainty
            spread_histograms = self.spread.histograms(2.0 * spread, fused, target)
        return FrameFigures(self.iou.measure(fused, target), visible,
                            calibration_histogram(fused, target, CALIBRATION_BINS), ged, spread_histograms,
                            confusion_by_threshold(fused, target, SWEPT_THRESHOLDS))

    def add_measured(self, frame: FrameFigures) -> None:
        """Add one frame by its `measure`ments."""
        self.iou.add_counts(frame.counts)
        if frame.visible is not None:
            self.visible.add_counts(frame.visible)
        self.calibration += frame.calibration
        self.swept += frame.swept
        if frame.ged is not None:
            self.ged.append(frame.ged)
        if frame.spread is not None:
            self.spread.add_histograms(*frame.spread)

    def ece(self) -> float:
        """Expected calibration error of every cell and class of the split, 10 equal-width bins."""
        return ece_from_histogram(self.calibration)

    def summary(self) -> dict[str, object]:
        """IoU per class both ways and their means, ECE, and GED^2 when candidates differ."""
        opv2v, cvt = self.iou.opv2v(), self.iou.cvt()
        out: dict[str, object] = {
            "frames": len(self.iou.frame_counts),
            "iou_opv2v": {n: finite_or_none(v) for n, v in zip(CLASS_NAMES, opv2v)},
            "iou_cvt": {n: finite_or_none(v) for n, v in zip(CLASS_NAMES, cvt)},
            "mean_iou_opv2v": finite_or_none(np.nanmean(opv2v)),  # over the three classes
            "mean_iou_cvt": finite_or_none(np.nanmean(cvt)),
            "ece": self.ece(),
            "by_threshold": self.threshold_curve(),
        }
        if self.visible.frame_counts:
            out["iou_opv2v"]["vehicle_visible"] = finite_or_none(self.visible.opv2v()[0])
            out["iou_cvt"]["vehicle_visible"] = finite_or_none(self.visible.cvt()[0])
        intervals = self.iou.bootstrap()
        for way in ("opv2v", "cvt"):
            out[f"iou_{way}_ci95"] = {n: [finite_or_none(v) for v in bounds]
                                      for n, bounds in zip(CLASS_NAMES, intervals[way])}
        if self.ged:
            out["ged2"] = float(np.mean(self.ged))
            wrong, right = self.spread.mean_score()
            out["spread"] = {"auroc_as_error_detector": finite_or_none(self.spread.auroc()),
                             "mean_where_wrong": wrong / 2.0, "mean_where_right": right / 2.0}
        return out

    def threshold_curve(self) -> dict[str, object]:
        """Accumulated precision, recall and IoU per class at each of SWEPT_THRESHOLDS."""
        tp, fp, fn = (self.swept[..., k].astype(np.float64) for k in range(3))
        with np.errstate(invalid="ignore", divide="ignore"):
            curves = {"precision": tp / (tp + fp), "recall": tp / (tp + fn), "iou_cvt": tp / (tp + fp + fn)}
        out: dict[str, object] = {"thresholds": list(SWEPT_THRESHOLDS)}
        for name, values in curves.items():
            out[name] = {n: [finite_or_none(v) for v in values[:, c]] for c, n in enumerate(CLASS_NAMES)}
        return out


def finite_or_none(value: float) -> float | None:
    """A float for JSON; NaN (undefined, e.g. a class never present) becomes None."""
    return None if not math.isfinite(float(value)) else float(value)


@torch.inference_mode()
def predict(model: torch.nn.Module, batch: dict[str, torch.Tensor], samples: int | None,
            generator: torch.Generator | None) -> dict[str, torch.Tensor]:
    """Fused probabilities (B, 3, H, W), candidate probabilities (B, N, 3, H, W), uncertainty.

    A cooperative batch (GroupsInMemory) also hands the model "present" and "agent_to_ego"; the
    outputs are the ego's."""
    inputs = {k: batch[k] for k in INPUT_KEYS + GROUP_KEYS if k in batch}
    out = model(inputs) if model.kind == "cvt" else model(inputs, samples=samples, generator=generator)
    return {"fused": torch.sigmoid(out["fused"]).float(), "candidates": torch.sigmoid(out["candidates"]).float(),
            "uncertainty": out["uncertainty"].float()}


def evaluate(model: torch.nn.Module, split: SplitInMemory | GroupsInMemory, *, samples: int | None = None,
             batch_size: int = 8, seed: int = 0, device: str = "cpu", diversity: bool = True,
             label_text: str = "eval") -> dict[str, object]:
    """Every figure of `model` on `split` (eval mode; the model is left in eval mode).

    "per_frame" holds each frame's name and confusion counts ("names" (F,), "counts" (F, 3, 3) of
    true positives, false positives, false negatives per class), for paired comparisons
    (coperc.eval.compare). "by_scenario" holds the same figures for each scenario of the split
    ("intersection", "highway", ...) alone, and, where the split's files record the weather,
    "by_weather" for each weather ("night, rain", ...) alone."""
    model.eval()
    generator = torch.Generator(device=device).manual_seed(seed)
    scores = Scores()
    # each sample's label under each grouping (None: the sample is in no group of it)
    labels = {"by_scenario": [scenario_of(name) for name in split.names],
              "by_weather": getattr(split, "weather", None) or [None] * len(split)}
    groups = {key: {label: Scores() for label in sorted({x for x in values if x is not None})}
              for key, values in labels.items()}
    starts = range(0, len(split), batch_size)
    for start in progress(starts, len(starts), label_text, unit="batches"):
        index = torch.arange(start, min(start + batch_size, len(split)))
        batch = split.batch(index, device)
        pred = predict(model, batch, samples, generator)
        target, visibility = batch["bev"].cpu().numpy(), batch["visibility"].cpu().numpy()
        fused, cands = pred["fused"].cpu().numpy(), pred["candidates"].cpu().numpy()
        spread = pred["uncertainty"].cpu().numpy()    # the model's own spread(): not computed twice
        for b, sample in enumerate(index.tolist()):
            frame = scores.measure(fused[b], cands[b], target[b], diversity, visibility[b], spread[b])
            scores.add_measured(frame)
            for key, values in labels.items():
                if values[sample] is not None:
                    groups[key][values[sample]].add_measured(frame)
    summary = scores.summary()
    # what `coperc compare` pairs: each frame's name and its (class, tp / fp / fn) counts
    summary["per_frame"] = {"names": list(split.names), "counts": np.stack(scores.iou.frame_counts).tolist()}
    for key, by_label in groups.items():
        if by_label:
            summary[key] = {label: part.summary() for label, part in by_label.items()}
    return summary


def scenario_of(sample_name: str) -> str:
    """The scenario of a sample named "<folder>/<cav>/<timestamp>" (`coperc.data.layout.scenario_of_folder`)."""
    return scenario_of_folder(sample_name.split("/", 1)[0])


def _heat(values: np.ndarray, top: float) -> np.ndarray:
    """(H, W) values in [0, top] -> RGB heat map."""
    scaled = np.clip(values / max(top, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def bev_panel(target: np.ndarray, panels: list[tuple[str, np.ndarray]], uncertainty: np.ndarray | None,
              scale: int = 2) -> np.ndarray:
    """One row: ground truth, then each (title, probabilities (3, H, W)), then the uncertainty map.

    The uncertainty (the candidates' spread, the largest of the three classes per cell) is drawn on
    its own scale, 0 to its maximum, which the title gives: the spread is a few hundredths where
    the map is wrong, which a fixed scale to 0.5 leaves nearly black.
    """
    tiles = [("ground truth", colour_bev(target))] + [(t, colour_bev(p)) for t, p in panels]
    if uncertainty is not None:
        spread = uncertainty.max(axis=0)
        top = float(spread.max())
        tiles.append((f"spread (0 to {top:.3f})", _heat(spread, top)))
    row = []
    for title, tile in tiles:
        big = cv2.resize(tile, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        row += [label(np.ascontiguousarray(big), title), np.full((big.shape[0], 3, 3), 255, np.uint8)]
    return np.concatenate(row[:-1], axis=1)
