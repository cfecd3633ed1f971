"""Paired comparison of two scored models (coperc.eval.compare, `coperc compare`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from coperc.cli import main
from coperc.eval.compare import ScoredFrames, pair, paired_difference, verdict
from coperc.eval.metrics import IoUAccumulator


def _counts(rng: np.random.Generator, frames: int, classes: int = 3) -> np.ndarray:
    """Random (frames, classes, 3) confusion counts, with some frames where a class is absent (0/0)."""
    counts = rng.integers(0, 50, size=(frames, classes, 3))
    counts[rng.random((frames, classes)) < 0.1] = 0
    return counts


def _accumulated(counts: np.ndarray) -> IoUAccumulator:
    acc = IoUAccumulator(counts.shape[1])
    for frame in counts:
        acc.add_counts(frame)
    return acc


def test_the_difference_is_that_of_the_two_models_figures():
    rng = np.random.default_rng(0)
    a, b = _counts(rng, 200), _counts(rng, 200)
    diff = paired_difference(a, b, resamples=200)
    assert diff["opv2v"][:, 0] == pytest.approx(_accumulated(a).opv2v() - _accumulated(b).opv2v())
    assert diff["cvt"][:, 0] == pytest.approx(_accumulated(a).cvt() - _accumulated(b).cvt())
    for rows in diff.values():
        assert np.all(rows[:, 1] <= rows[:, 0]) and np.all(rows[:, 0] <= rows[:, 2])


def test_pairing_sees_a_small_gain_that_separate_intervals_call_noise():
    # Frames differ a lot in difficulty (both models share it); A finds 3 more of ~100 cells everywhere.
    rng = np.random.default_rng(1)
    frames = 400
    positives = rng.integers(20, 200, size=frames)
    found_b = (positives * rng.uniform(0.1, 0.9, size=frames)).astype(int)
    found_a = np.minimum(found_b + 3, positives)

    def counts(found: np.ndarray) -> np.ndarray:
        return np.stack([found, np.full(frames, 10), positives - found], axis=-1)[:, None]  # (F, 1, 3)

    a, b = counts(found_a), counts(found_b)
    low, high = paired_difference(a, b)["opv2v"][0, 1:]
    assert low > 0 and verdict(0.01, low, high, "A", "B") == "A ahead"
    separate = [_accumulated(c).bootstrap()["opv2v"][0] for c in (a, b)]
    assert separate[0][0] < separate[1][1]   # the single-model intervals overlap


def test_a_model_against_itself_differs_by_nothing():
    counts = _counts(np.random.default_rng(2), 50)
    diff = paired_difference(counts, counts, resamples=100)
    assert np.all(diff["opv2v"][np.isfinite(diff["opv2v"])] == 0.0)
    assert verdict(0.0, 0.0, 0.0, "A", "B") == "no difference"
    assert verdict(-0.02, -0.03, -0.01, "A", "B") == "B ahead"


def test_frames_pair_up_by_name_in_any_order():
    counts = _counts(np.random.default_rng(3), 4)
    a = ScoredFrames("a", ["s/1/000000", "s/1/000001", "s/2/000000", "s/2/000001"], counts)
    b = ScoredFrames("b", ["s/2/000001", "s/1/000001", "s/1/000000"], counts[[3, 1, 0]] + 1)
    got_a, got_b, names = pair(a, b)
    assert names == ["s/1/000000", "s/1/000001", "s/2/000001"]
    assert np.array_equal(got_a, counts[[0, 1, 3]]) and np.array_equal(got_b, counts[[0, 1, 3]] + 1)
    with pytest.raises(ValueError, match="share no frame"):
        pair(a, ScoredFrames("c", ["other/1/000000"], counts[:1]))


def _report(path: Path, models: dict[str, np.ndarray], names: list[str]) -> Path:
    figures = {key: {"kind": "tvb", "per_frame": {"names": names, "counts": c.tolist()}} for key, c in models.items()}
    path.write_text(json.dumps({"models": figures}))
    return path


def test_compare_reads_one_file_with_two_models_or_two_files(tmp_path, capsys):
    rng = np.random.default_rng(4)
    names = [f"s/1/{k:06d}" for k in range(30)]
    a, b = _counts(rng, 30), _counts(rng, 30)
    both = _report(tmp_path / "both.json", {"tvb.pt": a, "cvt.pt": b}, names)
    out = tmp_path / "diff.json"
    assert main(["compare", str(both), "--resamples", "50", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "A = tvb.pt" in printed and "B = cvt.pt" in printed and "30 frames paired" in printed
    figures = json.loads(out.read_text())
    expected = _accumulated(a).opv2v()[0] - _accumulated(b).opv2v()[0]
    assert figures["opv2v"]["vehicle"]["difference"] == pytest.approx(expected)

    one = _report(tmp_path / "one.json", {"x.pt": a}, names)
    other = _report(tmp_path / "other.json", {"y.pt": a}, names[::-1])   # same counts, names reversed
    assert main(["compare", str(one), str(other)]) == 0
    assert "30 frames paired" in capsys.readouterr().out


@pytest.mark.parametrize("case, says", [
    ("absent", "no such file"),
    ("not json", "not a readable JSON file"),
    ("no models", "not written by coperc eval --json"),
    ("old report", "has no per-frame counts; score it again"),
    ("one model alone", "holds 1 model(s)"),
    ("other traffic", "share no frame"),
])
def test_compare_errors_name_the_file_and_the_problem(tmp_path, capsys, case, says):
    counts = _counts(np.random.default_rng(5), 3)
    good = _report(tmp_path / "good.json", {"x.pt": counts}, ["s/1/0", "s/1/1", "s/1/2"])
    files = {
        "absent": [tmp_path / "absent.json"],
        "not json": [tmp_path / "bad.json"],
        "no models": [tmp_path / "empty.json"],
        "old report": [tmp_path / "old.json", good],
        "one model alone": [good],
        "other traffic": [good, _report(tmp_path / "far.json", {"y.pt": counts}, ["t/1/0", "t/1/1", "t/1/2"])],
    }[case]
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "empty.json").write_text("{}")
    (tmp_path / "old.json").write_text(json.dumps({"models": {"x.pt": {"kind": "tvb", "iou_opv2v": {}}}}))
    assert main(["compare", *map(str, files)]) == 2
    err = capsys.readouterr().err
    assert says in err and ("share no frame" in says or str(files[0]) in err)
