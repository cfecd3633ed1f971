"""Weight averaging of checkpoints (`coperc average`, coperc.models.average)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from coperc.cli import main
from coperc.models import PRESETS, CheckpointError, CooperativeTVB, load, save
from coperc.models.average import average_checkpoints
from coperc.models.tvb import TVB

TINY = dataclasses.replace(
    PRESETS["tvb"], bev_height=32, bev_width=32, bev_resolution=2.0, backbone_widths=(8, 8, 16, 16),
    embed_dim=16, heads=2, decoder_channels=(8, 8), latent_channels=(8, 8, 8), head_channels=8, baf_hidden=8,
    samples=3, train_samples=2)


def _tvb(seed: int, config=TINY) -> TVB:
    torch.manual_seed(seed)
    model = TVB.from_config(config)
    with torch.no_grad():   # BatchNorm statistics as a trained model has them, different per seed
        for name, buffer in model.named_buffers():
            if name.endswith("running_mean"):
                buffer.normal_()
            elif name.endswith("num_batches_tracked"):
                buffer.fill_(100 + seed)
    return model


def test_the_average_is_the_mean_of_every_weight_and_buffer(tmp_path):
    models = [_tvb(seed) for seed in (1, 2, 3)]
    paths = [tmp_path / f"seed{i}.pt" for i in range(3)]
    for model, path in zip(models, paths):
        save(path, model, model.config)
    assert main(["average", *map(str, paths), "--out", str(tmp_path / "soup.pt")]) == 0
    soup = load(tmp_path / "soup.pt")    # weights_only, as every load
    assert soup.kind == "tvb" and soup.config == TINY
    states = [m.state_dict() for m in models]
    for key, value in soup.model.state_dict().items():
        if value.is_floating_point():
            expected = (states[0][key] + states[1][key] + states[2][key]) / 3
            torch.testing.assert_close(value, expected, rtol=1e-6, atol=1e-7, msg=key)
            assert value.dtype == states[0][key].dtype
        else:
            assert torch.equal(value, states[0][key]), key   # integer counters: the first's
    assert [a["path"] for a in soup.extra["averaged_from"]] == [str(p) for p in paths]
    assert all(len(a["sha256"]) == 64 for a in soup.extra["averaged_from"])


def test_averaging_refuses_what_is_not_one_model(tmp_path, capsys):
    save(tmp_path / "a.pt", _tvb(1), TINY)
    wider = dataclasses.replace(TINY, head_channels=16)
    save(tmp_path / "b.pt", _tvb(2, wider), wider)
    assert main(["average", str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(tmp_path / "c.pt")]) == 2
    err = capsys.readouterr().err
    assert "b.pt does not match" in err and "a.pt in its model config;" in err
    assert not (tmp_path / "c.pt").exists()
    with pytest.raises(CheckpointError, match="at least two checkpoints, got 1"):
        average_checkpoints([tmp_path / "a.pt"], tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match="would overwrite"):
        average_checkpoints([tmp_path / "a.pt", tmp_path / "a.pt"], tmp_path / "a.pt")
    with pytest.raises(CheckpointError, match="checkpoint not found: .*missing.pt"):
        average_checkpoints([tmp_path / "a.pt", tmp_path / "missing.pt"], tmp_path / "c.pt")


def test_cooperative_checkpoints_over_one_base_average_and_keep_pointing_at_it(tmp_path):
    tvb = _tvb(0)
    base = tmp_path / "tvb.pt"
    save(base, tvb, tvb.config)
    paths = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        coop = CooperativeTVB.from_tvb(tvb, "fcooper")
        with torch.no_grad():
            coop.base.head.residual.out.weight.normal_()   # the trained part differs per seed
        paths.append(tmp_path / f"coop{seed}.pt")
        save(paths[-1], coop, coop.config, frozen_from=base, frozen=["encoder", "prior"])
    soup = average_checkpoints(paths, tmp_path / "out" / "soup.pt")
    stored = torch.load(tmp_path / "out" / "soup.pt", weights_only=True)
    assert stored["extra"]["base"]["parts"] == ["encoder", "prior"]
    assert not any(k.startswith("base.encoder.") for k in stored["state_dict"])
    a, b = (load(p).model.state_dict() for p in paths)
    key = "base.head.residual.out.weight"
    torch.testing.assert_close(soup.model.state_dict()[key], (a[key] + b[key]) / 2)
    assert soup.extra["fusion"]["name"] == "fcooper"
    for name, value in soup.model.base.encoder.state_dict().items():
        assert torch.equal(value, tvb.encoder.state_dict()[name]), name

    other = tmp_path / "other.pt"        # over another base: refused
    save(other, _tvb(5), TINY)
    coop = CooperativeTVB.from_tvb(load(other).model, "fcooper")
    save(tmp_path / "coop3.pt", coop, coop.config, frozen_from=other, frozen=["encoder", "prior"])
    with pytest.raises(CheckpointError, match="coop3.pt does not match .*coop1.pt in its frozen base;"):
        average_checkpoints([paths[0], tmp_path / "coop3.pt"], tmp_path / "bad.pt")
