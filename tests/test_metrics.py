"""Metrics against brute-force definitions."""

import numpy as np

from coperc.eval.metrics import (IoUAccumulator, confusion, expected_calibration_error,
                                 generalised_energy_distance, iou_from_counts)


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
