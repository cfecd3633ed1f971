"""Metrics against brute-force definitions."""

import math

import numpy as np
import pytest

from coperc.eval.evaluate import SWEPT_THRESHOLDS, Scores, scenario_of
from coperc.eval.metrics import (ErrorDetector, IoUAccumulator, confusion, confusion_by_threshold,
                                 expected_calibration_error, generalised_energy_distance, iou_from_counts)


def test_iou_against_set_definition():
    rng = np.random.default_rng(0)
    prob = rng.random((3, 16, 16))
    target = rng.random((3, 16, 16)) > 0.7
    iou = iou_from_counts(confusion(prob, target))
    for c in range(3):
        p, t = prob[c] >= 0.5, target[c]
        assert np.isclose(iou[c], (p & t).sum() / (p | t).sum())


def test_opv2v_and_cvt_styles_differ_as_defined():
    acc = IoUAccumulator(classes=1)
    big = np.zeros((1, 10, 10)); big[0, :5] = 1          # 50 cells, predicted perfectly
    small_t = np.zeros((1, 10, 10)); small_t[0, 0, 0] = 1  # 1 cell, missed
    acc.add(big, big)
    acc.add(np.zeros((1, 10, 10)), small_t)
    acc.add(np.zeros((1, 10, 10)), np.zeros((1, 10, 10)))  # empty frame: undefined, skipped
    assert np.isclose(acc.opv2v()[0], 0.5)        # mean of 1.0 and 0.0
    assert np.isclose(acc.cvt()[0], 50 / 51)      # summed counts


def test_mask_restricts_counts():
    prob = np.ones((1, 4, 4)); target = np.zeros((1, 4, 4))
    mask = np.zeros((4, 4), bool); mask[0, 0] = True
    assert confusion(prob, target, mask=mask)[0].tolist() == [0, 1, 0]


def test_ece_is_zero_for_calibrated_and_large_for_overconfident():
    rng = np.random.default_rng(1)
    p = rng.random(200000)
    y = rng.random(200000) < p
    assert expected_calibration_error(p, y) < 0.01
    assert expected_calibration_error(np.ones(1000), np.zeros(1000)) == 1.0


def test_ged_brute_force():
    rng = np.random.default_rng(2)
    s = rng.random((4, 2, 6, 6)) > 0.5
    y = rng.random((1, 2, 6, 6)) > 0.5
    d = lambda a, b: 1 - (a & b).sum() / (a | b).sum()
    cross = np.mean([d(a, y[0]) for a in s])
    within = np.mean([d(s[i], s[j]) for i in range(4) for j in range(4) if i != j])
    assert np.isclose(generalised_energy_distance(s, y), 2 * cross - within)
    same = np.repeat(y, 3, axis=0)
    assert np.isclose(generalised_energy_distance(same, y), 0.0)


def test_spread_auroc_matches_the_pairwise_definition():
    rng = np.random.default_rng(3)
    score = (rng.integers(0, 50, size=(3, 6, 7)) + 0.5) / 50.0  # bin centres: one value per bin
    prob, target = rng.random((3, 6, 7)), rng.random((3, 6, 7)) > 0.6
    detector = ErrorDetector(bins=50)
    detector.add(score, prob, target)
    wrong = (prob >= 0.5) != target
    s_wrong, s_right = score[wrong], score[~wrong]
    pairs = (s_wrong[:, None] > s_right[None]).sum() + 0.5 * (s_wrong[:, None] == s_right[None]).sum()
    assert detector.auroc() == pytest.approx(pairs / (len(s_wrong) * len(s_right)), abs=1e-12)
    perfect = ErrorDetector(bins=10)
    perfect.add(wrong.astype(float) * 0.95, prob, target)        # high exactly where wrong
    assert perfect.auroc() == pytest.approx(1.0)
    assert math.isnan(ErrorDetector().auroc())


def test_bootstrap_interval_holds_the_estimate_and_narrows_with_more_frames():
    rng = np.random.default_rng(0)

    def accumulated(frames: int) -> IoUAccumulator:
        acc = IoUAccumulator(2)
        for _ in range(frames):
            target = rng.random((2, 8, 8)) > 0.5
            acc.add(np.where(rng.random((2, 8, 8)) < 0.8, target, ~target).astype(float), target)
        return acc

    few, many = accumulated(20), accumulated(500)
    for acc in (few, many):
        bounds = acc.bootstrap(resamples=400)
        for way, point in (("opv2v", acc.opv2v()), ("cvt", acc.cvt())):
            assert np.all(bounds[way][:, 0] <= point) and np.all(point <= bounds[way][:, 1])
    width = lambda acc: np.diff(acc.bootstrap(resamples=400)["opv2v"], axis=1)
    assert np.all(width(many) < 0.5 * width(few))
    same = IoUAccumulator(1)
    for _ in range(5):
        same.add(np.ones((1, 2, 2)), np.array([[[1, 0], [1, 1]]]))
    np.testing.assert_allclose(same.bootstrap()["cvt"], [[0.75, 0.75]])


def test_threshold_curve_against_brute_force():
    rng = np.random.default_rng(3)
    frames = [(rng.random((3, 16, 16)), rng.random((3, 16, 16)) < 0.3) for _ in range(4)]
    thresholds = (0.2, 0.5, 0.7)
    counts = confusion_by_threshold(frames[0][0], frames[0][1], thresholds)
    for i, t in enumerate(thresholds):
        assert np.array_equal(counts[i], confusion(frames[0][0], frames[0][1], t))

    scores = Scores()
    for prob, target in frames:
        scores.add(prob, prob[None], target, diversity=False)
    summary = scores.summary()
    curve = summary["by_threshold"]
    assert curve["thresholds"] == list(SWEPT_THRESHOLDS)
    prob = np.stack([f[0] for f in frames])
    target = np.stack([f[1] for f in frames])
    for c, name in enumerate(("vehicle", "drivable", "lane")):
        for i, t in enumerate(SWEPT_THRESHOLDS):
            pred, true = prob[:, c] >= t, target[:, c]
            tp, fp, fn = (pred & true).sum(), (pred & ~true).sum(), (~pred & true).sum()
            assert curve["precision"][name][i] == pytest.approx(tp / (tp + fp))
            assert curve["recall"][name][i] == pytest.approx(tp / (tp + fn))
            assert curve["iou_cvt"][name][i] == pytest.approx(tp / (tp + fp + fn))
        assert curve["iou_cvt"][name][SWEPT_THRESHOLDS.index(0.5)] == pytest.approx(summary["iou_cvt"][name])
        assert np.all(np.diff(curve["recall"][name]) <= 0)      # a higher threshold never finds more


def test_scenario_of_a_sample_is_its_folder_before_the_seed():
    assert scenario_of("roundabout_seed12002_part0001/3/000010") == "roundabout"
    assert scenario_of("intersection_seed11005/0/000000") == "intersection"
    assert scenario_of("my_highway_seed7/1/000002") == "my_highway"      # underscores in the name survive
    assert scenario_of("hand-made/0/000000") == "hand-made"              # not written by coperc dataset


def test_the_spread_is_drawn_on_its_own_scale():
    """A spread of a few hundredths (what candidates differ by where the map is wrong) fills the
    heat map's range: its largest cell gets the colour map's top, a zero cell its bottom."""
    import cv2
    from coperc.eval.evaluate import bev_panel
    h = w = 32
    target = np.zeros((3, h, w), bool)
    spread = np.zeros((3, h, w), np.float32)
    spread[1, -1, -1] = 0.03                       # bottom right, away from the title
    row = bev_panel(target, [("fused", np.full((3, h, w), 0.5, np.float32))], spread, scale=1)
    tile = row[:, -w:]                             # the last tile is the spread's
    inferno = cv2.cvtColor(cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)[0]
    assert np.array_equal(tile[-1, -1], inferno[1]) and np.array_equal(tile[-1, 0], inferno[0])
