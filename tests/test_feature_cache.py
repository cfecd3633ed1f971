"""The disk cache of cooperative groups and their frozen encoder's features (coperc.data.feature_cache)."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import pytest
import torch

from coperc.cli import main
from coperc.data import feature_cache
from coperc.data.feature_cache import groups_with_features
from coperc.data.groups import GroupsInMemory
from coperc.models import PRESETS, load
from coperc.models.tvb import TVB

TINY = dataclasses.replace(
    PRESETS["tvb"], bev_height=32, bev_width=32, bev_resolution=2.0, backbone_widths=(8, 8, 16, 16),
    embed_dim=16, heads=2, decoder_channels=(8, 8), latent_channels=(8, 8, 8), head_channels=8)
OPTIONS = {"egos": "all", "comm_range_m": 100.0}


def _encoder(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return TVB.from_config(TINY).encoder


def _cached(data: Path, cache: Path, encoder: torch.nn.Module, **options) -> GroupsInMemory:
    return groups_with_features(data, "train", encoder, repr(TINY), cache_dir=cache, **(OPTIONS | options))


def test_a_second_load_reads_the_cache_and_gets_the_same_groups(tiny_data, tmp_path, monkeypatch, capsys):
    encoder = _encoder()
    fresh = GroupsInMemory.load(tiny_data, "train", **OPTIONS)
    fresh.cache_features(encoder)
    first = _cached(tiny_data, tmp_path, encoder)
    assert "cached in" in capsys.readouterr().err
    (path,) = tmp_path.iterdir()
    assert torch.load(path, weights_only=True)["groups"]["images"].untyped_storage().nbytes() == 0   # no pixels
    torch.testing.assert_close(first.features, fresh.features)

    def no_reading(*args, **kwargs):
        raise AssertionError("the dataset was read again")

    monkeypatch.setattr(GroupsInMemory, "load", no_reading)
    again = _cached(tiny_data, tmp_path, encoder)
    assert "read from" in capsys.readouterr().err
    assert len(again.images) == 0 and again.images.shape[1:] == fresh.images.shape[1:]
    assert again.names == fresh.names and again.skipped == fresh.skipped
    for name in ("features", "slots", "present", "agent_to_ego", "age", "bev", "visibility", "visibility_corp"):
        assert torch.equal(getattr(again, name), getattr(first, name)), name
    index = torch.arange(len(again))
    assert torch.equal(again.batch(index)["features"], first.batch(index)["features"])
    with pytest.raises(ValueError, match="hold no images"):
        again.cache_features(encoder)


def test_a_change_to_the_weights_the_data_or_the_options_misses_the_cache(tiny_data, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_data, data)
    cache = tmp_path / "cache"
    encoder = _encoder()
    _cached(data, cache, encoder)
    _cached(data, cache, encoder)
    assert len(list(cache.iterdir())) == 1
    with torch.no_grad():
        next(encoder.parameters()).add_(1e-3)
    _cached(data, cache, encoder)
    assert len(list(cache.iterdir())) == 2
    _cached(data, cache, encoder, limit=1)
    assert len(list(cache.iterdir())) == 3
    some_file = next(p for p in sorted((data / "train").rglob("*")) if p.is_file())
    stat = some_file.stat()
    os.utime(some_file, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    _cached(data, cache, encoder)
    assert len(list(cache.iterdir())) == 4
    description = repr(dataclasses.replace(TINY, pillar_heights=(0.0, 1.0)))
    key = feature_cache.fingerprint(data, "train", encoder, description, "cpu", OPTIONS)
    assert key != feature_cache.fingerprint(data, "train", encoder, repr(TINY), "cpu", OPTIONS)


def test_an_unreadable_cache_file_is_reported_and_rebuilt(tiny_data, tmp_path, capsys):
    encoder = _encoder()
    good = _cached(tiny_data, tmp_path, encoder)
    (path,) = tmp_path.iterdir()
    path.write_bytes(path.read_bytes()[:100])       # cut short, as by a full disk or a killed run
    capsys.readouterr()
    rebuilt = _cached(tiny_data, tmp_path, encoder)
    err = capsys.readouterr().err
    assert f"feature cache {path} cannot be read" in err and "cached in" in err
    torch.testing.assert_close(rebuilt.features, good.features)
    assert len(_cached(tiny_data, tmp_path, encoder).images) == 0     # the rebuilt file reads


def test_coperc_train_with_a_feature_cache(tiny_data, frozen_coop_setup, tmp_path, capsys):
    config, start, _ = frozen_coop_setup
    cache = tmp_path / "cache"
    args = ["train", "--config", str(config), "--data", str(tiny_data), "--init-from", str(start)]
    assert main(args + ["--out", str(tmp_path / "a"), "--fusion", "attfuse", "--feature-cache", str(cache)]) == 0
    assert "cached in" in capsys.readouterr().err and len(list(cache.iterdir())) == 2   # train and validate
    assert main(args + ["--out", str(tmp_path / "b"), "--fusion", "attfuse", "--feature-cache", str(cache)]) == 0
    assert capsys.readouterr().err.count("read from") == 2
    a, b = (load(tmp_path / run / "best.pt").model.state_dict() for run in ("a", "b"))
    for name in a:
        torch.testing.assert_close(a[name], b[name], msg=name)

    default = Path(os.environ["XDG_CACHE_HOME"]) / "coperc" / "features"
    assert main(args + ["--out", str(tmp_path / "c"), "--fusion", "fcooper", "--no-feature-cache"]) == 0
    assert not default.exists()
    assert main(args + ["--out", str(tmp_path / "d"), "--fusion", "fcooper"]) == 0
    assert len(list(default.iterdir())) == 2
    with pytest.raises(SystemExit):
        main(args + ["--out", str(tmp_path / "e"), "--fusion", "fcooper", "--no-feature-cache",
                     "--feature-cache", str(cache)])
    assert "not allowed with argument" in capsys.readouterr().err
