"""Segmentation metrics: IoU the OPV2V way and the CVT way, calibration, candidate diversity.

All functions take numpy arrays of probabilities in [0, 1] and binary targets, classes first:
(C, H, W) for one frame. OPV2V (CoBEVT's inference_camera.py) computes IoU per frame over the
whole map and averages over frames; CVT sums true/false positives over the whole split first.
Both are kept, because they differ a lot for rare classes (a frame with no vehicle in view
scores 0 or is undefined per frame, but adds nothing to the accumulated counts).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

THRESHOLD = 0.5


def confusion(prob: np.ndarray, target: np.ndarray, threshold: float = THRESHOLD,
              mask: np.ndarray | None = None) -> np.ndarray:
    """(C, 3) counts of true positives, false positives, false negatives per class.

    `mask` (H, W), when given, restricts the count to cells where it is true.
    """
    pred = np.asarray(prob) >= threshold
    tgt = np.asarray(target) > 0.5
    if mask is not None:
        keep = np.asarray(mask, dtype=bool)[None]
        pred, tgt = pred & keep, tgt & keep
    axes = tuple(range(1, pred.ndim))
    tp = np.sum(pred & tgt, axis=axes)
    fp = np.sum(pred & ~tgt, axis=axes)
    fn = np.sum(~pred & tgt, axis=axes)
    return np.stack([tp, fp, fn], axis=-1).astype(np.int64)


def confusion_by_threshold(prob: np.ndarray, target: np.ndarray, thresholds: tuple[float, ...]) -> np.ndarray:
    """(T, C, 3) confusion counts: `confusion` at each of the T thresholds."""
    return np.stack([confusion(prob, target, t) for t in thresholds])


def iou_from_counts(counts: np.ndarray) -> np.ndarray:
    """IoU per class from (C, 3) counts; a class with no positive anywhere scores NaN."""
    tp, fp, fn = counts[..., 0], counts[..., 1], counts[..., 2]
    union = tp + fp + fn
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / np.maximum(union, 1), np.nan)


def opv2v_of_resamples(counts: np.ndarray, picks: np.ndarray) -> np.ndarray:
    """Per-frame IoU averaged over the frames where a class is defined, for each row of frame
    indices `picks` (R, F'): counts (F, C, 3) -> (R, C), NaN where a class is defined in no pick."""
    ious = iou_from_counts(counts)                                                # (F, C)
    defined = np.isfinite(ious)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(defined, ious, 0.0)[picks].sum(1) / defined[picks].sum(1)


def cvt_of_resamples(counts: np.ndarray, picks: np.ndarray) -> np.ndarray:
    """IoU from the counts summed over each row of frame indices `picks` (R, F'): (F, C, 3) -> (R, C)."""
    return iou_from_counts(counts[picks].sum(1))


def percentile_bounds(values: np.ndarray, level: float = 0.95) -> np.ndarray:
    """(R, C) resampled figures -> (C, 2) percentile interval per column over its finite values,
    NaN for a column with none."""
    tail = (1.0 - level) / 2.0 * 100.0
    out = np.full((values.shape[1], 2), np.nan)
    for c in range(values.shape[1]):
        col = values[:, c][np.isfinite(values[:, c])]
        if len(col):
            out[c] = np.percentile(col, [tail, 100.0 - tail])
    return out


@dataclass
class IoUAccumulator:
    """Collects per-frame IoU (OPV2V style) and summed counts (CVT style) for C classes."""

    classes: int
    threshold: float = THRESHOLD
    counts: np.ndarray | None = None
    frame_counts: list[np.ndarray] = field(default_factory=list)  # (C, 3) per frame

    @property
    def per_frame(self) -> list[np.ndarray]:
        """Per-frame IoU per class, from each frame's counts. A frame where a class is neither
        present nor predicted has an empty union (0/0): NaN, left out of the per-frame mean
        rather than counted as 0 or 1."""
        return [iou_from_counts(c) for c in self.frame_counts]

    def add(self, prob: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Add one frame: (C, H, W) probabilities and targets."""
        self.add_counts(self.measure(prob, target, mask))

    def measure(self, prob: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """One frame's (C, 3) `confusion` counts at this accumulator's threshold, what `add` adds."""
        return confusion(prob, target, self.threshold, mask)

    def add_counts(self, c: np.ndarray) -> None:
        """Add one frame by its (C, 3) `measure` counts."""
        self.counts = c if self.counts is None else self.counts + c
        self.frame_counts.append(c)

    def opv2v(self) -> np.ndarray:
        """Per-class IoU computed per frame, averaged over the frames where it is defined."""
        if not self.frame_counts:
            return np.full(self.classes, np.nan)
        stack = iou_from_counts(np.stack(self.frame_counts))
        with np.errstate(invalid="ignore"):
            return np.array([np.nanmean(col) if np.isfinite(col).any() else np.nan for col in stack.T])

    def cvt(self) -> np.ndarray:
        """Per-class IoU from true/false positives summed over all frames."""
        if self.counts is None:
            return np.full(self.classes, np.nan)
        return iou_from_counts(self.counts)

    def bootstrap(self, resamples: int = 1000, seed: int = 0, level: float = 0.95) -> dict[str, np.ndarray]:
        """Percentile bootstrap over frames: {"opv2v": (C, 2), "cvt": (C, 2)} lower and upper bounds.

        Frames are resampled with replacement, both IoUs recomputed on each resample; a class
        undefined on every frame has NaN bounds. Frames of one sequence are correlated, so the
        interval is a lower bound on the uncertainty about unseen traffic.
        """
        if not self.frame_counts:
            return {"opv2v": np.full((self.classes, 2), np.nan), "cvt": np.full((self.classes, 2), np.nan)}
        counts = np.stack(self.frame_counts)                                      # (F, C, 3)
        picks = np.random.default_rng(seed).integers(0, len(counts), size=(resamples, len(counts)))
        return {"opv2v": percentile_bounds(opv2v_of_resamples(counts, picks), level),
                "cvt": percentile_bounds(cvt_of_resamples(counts, picks), level)}


@dataclass
class ErrorDetector:
    """How well a per-cell score (the candidates' spread) flags the cells the fused map gets wrong.

    Scores in [0, 1] are binned (`bins` equal-width bins), one histogram for wrong cells and one
    for right ones, so a whole split costs no memory; AUROC comes from the two histograms, ties
    within a bin counted half (exact for scores that fall on distinct bins).
    """

    bins: int = 1000
    wrong: np.ndarray = field(default_factory=lambda: np.zeros(0))
    right: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def add(self, score: np.ndarray, prob: np.ndarray, target: np.ndarray, threshold: float = THRESHOLD) -> None:
        """One frame: per-cell score, fused probabilities and targets, all (C, H, W)."""
        self.add_histograms(*self.histograms(score, prob, target, threshold))

    def histograms(self, score: np.ndarray, prob: np.ndarray, target: np.ndarray,
                   threshold: float = THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
        """One frame's (wrong, right) score histograms, what `add` adds."""
        index = np.clip((np.asarray(score) * self.bins).astype(np.int64), 0, self.bins - 1)
        error = (np.asarray(prob) >= threshold) != (np.asarray(target) > 0.5)
        return np.bincount(index[error], minlength=self.bins), np.bincount(index[~error], minlength=self.bins)

    def add_histograms(self, wrong: np.ndarray, right: np.ndarray) -> None:
        """Add one frame by its `histograms`."""
        if not len(self.wrong):
            self.wrong, self.right = np.zeros(self.bins), np.zeros(self.bins)
        self.wrong += wrong
        self.right += right

    def auroc(self) -> float:
        """P(score of a wrong cell > score of a right cell); NaN without both kinds of cell."""
        n_wrong, n_right = self.wrong.sum(), self.right.sum()
        if not n_wrong or not n_right:
            return float("nan")
        right_below = np.cumsum(self.right) - self.right                 # right cells in lower bins
        return float((self.wrong * (right_below + 0.5 * self.right)).sum() / (n_wrong * n_right))

    def mean_score(self) -> tuple[float, float]:
        """Mean binned score (bin centre) of the wrong cells and of the right ones."""
        centres = (np.arange(self.bins) + 0.5) / self.bins
        return (float((self.wrong * centres).sum() / max(self.wrong.sum(), 1)),
                float((self.right * centres).sum() / max(self.right.sum(), 1)))


def calibration_histogram(prob: np.ndarray, target: np.ndarray, bins: int = 10) -> np.ndarray:
    """(3, bins): per equal-width confidence bin, the cell count, summed confidence, summed positives.

    Each cell and class is one binary prediction with confidence p of being positive.
    Histograms of several frames add up to the histogram of all of them.
    """
    p = np.asarray(prob, dtype=np.float64).ravel()
    y = (np.asarray(target) > 0.5).ravel()
    which = np.clip(np.digitize(p, np.linspace(0.0, 1.0, bins + 1)[1:-1]), 0, bins - 1)
    return np.stack([np.bincount(which, minlength=bins), np.bincount(which, weights=p, minlength=bins),
                     np.bincount(which, weights=y, minlength=bins)])


def ece_from_histogram(histogram: np.ndarray) -> float:
    """ECE from a `calibration_histogram`: sum over bins of |summed confidence - summed positives| / cells,
    which is the bin-weighted |mean confidence - accuracy| gap."""
    count, conf, pos = histogram
    return float(np.abs(conf - pos).sum() / max(count.sum(), 1.0))


def expected_calibration_error(prob: np.ndarray, target: np.ndarray, bins: int = 10) -> float:
    """ECE of per-cell binary probabilities: the bin-weighted |confidence - accuracy| gap."""
    return ece_from_histogram(calibration_histogram(prob, target, bins))


def _pairwise_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) matrix of 1 - IoU between binary maps (all classes pooled).

    Intersections come from one matrix product of the flattened maps; two empty maps are identical.
    """
    fa = a.reshape(len(a), -1).astype(np.float32)
    fb = b.reshape(len(b), -1).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    return np.where(union > 0, 1.0 - inter / np.maximum(union, 1.0), 0.0)


def _mean_off_diagonal(d: np.ndarray) -> float:
    n = len(d)
    return float((d.sum() - np.trace(d)) / (n * (n - 1))) if n > 1 else 0.0


def generalised_energy_distance(samples: np.ndarray, targets: np.ndarray) -> float:
    """GED^2 = 2 E[d(S, Y)] - E[d(S, S')] - E[d(Y, Y')] with d = 1 - IoU.

    samples: (N, C, H, W) binary candidate maps; targets: (M, C, H, W) binary ground truths
    (M = 1 for one annotation). Expectations run over all pairs, S' != S and Y' != Y.
    """
    s = np.asarray(samples) > 0.5
    y = np.asarray(targets) > 0.5
    cross = float(_pairwise_distance(s, y).mean())
    return 2.0 * cross - _mean_off_diagonal(_pairwise_distance(s, s)) - _mean_off_diagonal(_pairwise_distance(y, y))
