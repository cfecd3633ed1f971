"""Paired comparison of two scored models: the difference of their IoUs, with a 95 % interval.

Two models scored on the same frames make the same easy and hard frames; most of the spread of
either model's per-frame IoU is shared. Comparing their separate intervals ignores that and
calls many real differences noise. The paired bootstrap resamples frames once for both models
and takes the difference on each resample, so the shared part cancels.

Frames are matched by sample name ("scenario/cav/timestamp"), so a model scored on a dataset and
one scored on the same traffic written again (other cameras, another image size) pair up too.
Frames of one sequence are correlated: like the single-model intervals, these understate the
uncertainty about unseen traffic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coperc.eval.metrics import cvt_of_resamples, opv2v_of_resamples, percentile_bounds


@dataclass(frozen=True)
class ScoredFrames:
    """One model's per-frame confusion counts: names (F,), counts (F, C, 3) of (tp, fp, fn)."""

    label: str
    names: list[str]
    counts: np.ndarray


def pair(a: ScoredFrames, b: ScoredFrames) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The counts of the frames both scored, in a's order: (counts_a, counts_b, names).

    Raises ValueError when they share no frame or score different classes."""
    if a.counts.shape[1:] != b.counts.shape[1:]:
        raise ValueError(f"{a.label} scores {a.counts.shape[1]} classes, {b.label} {b.counts.shape[1]}")
    where_b = {name: k for k, name in enumerate(b.names)}
    common = [(k, where_b[name]) for k, name in enumerate(a.names) if name in where_b]
    if not common:
        raise ValueError(f"{a.label} and {b.label} share no frame (frames pair up by sample name): "
                         "were they scored on the same traffic?")
    ia, ib = (np.array(side) for side in zip(*common))
    return a.counts[ia], b.counts[ib], [a.names[k] for k in ia]


def paired_difference(counts_a: np.ndarray, counts_b: np.ndarray, resamples: int = 1000, seed: int = 0,
                      level: float = 0.95) -> dict[str, np.ndarray]:
    """IoU of a minus IoU of b on the same frames (counts (F, C, 3) each, frame k of both the same).

    Returns {"opv2v": (C, 3), "cvt": (C, 3)}: per class the difference of the per-frame (OPV2V)
    or accumulated (CVT) IoU over all frames, then the percentile bootstrap's lower and upper
    bounds, resampling frames with replacement for both models at once. NaN where a class is
    undefined for either model.
    """
    if counts_a.shape != counts_b.shape:
        raise ValueError(f"paired counts must have one shape, got {counts_a.shape} and {counts_b.shape}")
    frames = len(counts_a)
    everything = np.arange(frames)[None]
    picks = np.random.default_rng(seed).integers(0, frames, size=(resamples, frames))
    out = {}
    for way, score in (("opv2v", opv2v_of_resamples), ("cvt", cvt_of_resamples)):
        point = (score(counts_a, everything) - score(counts_b, everything))[0]    # (C,)
        bounds = percentile_bounds(score(counts_a, picks) - score(counts_b, picks), level)
        rows = np.column_stack([point, bounds])
        rows[~(np.isfinite(point) & np.isfinite(bounds).all(axis=1))] = np.nan
        out[way] = rows
    return out


def verdict(difference: float, low: float, high: float, a: str, b: str) -> str:
    """In words: which is ahead beyond the interval, or no difference."""
    if not np.isfinite(difference):
        return "undefined"
    if low > 0:
        return f"{a} ahead"
    if high < 0:
        return f"{b} ahead"
    return "no difference"
