"""CooperativeTVB (TVB + learned feature fusion), GroupsInMemory and `coperc train --fusion`.

Tiny configs and 48x64 images keep the file fast on one CPU thread."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from coperc.cli import main
from coperc.config import load_scenario
from coperc.data.groups import GroupsInMemory
from coperc.models.feature_fusion import KNOWN_FEATURE_FUSIONS
from coperc.geometry import pose_matrix
from coperc.models import PRESETS, CheckpointError, CooperativeTVB, ModelConfig, build_model, load, save
from coperc.models.checkpoint import WEIGHTS_DIR, load_cooperative, shipped_coop_checkpoint
from coperc.models.tvb import TVB
from coperc.sim.camera import CameraRig

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
IMAGE_HW = (48, 64)
TINY = dataclasses.replace(
    PRESETS["tvb"], bev_height=32, bev_width=32, bev_resolution=2.0, backbone_widths=(8, 8, 16, 16),
    embed_dim=16, heads=2, decoder_channels=(8, 8), latent_channels=(8, 8, 8), head_channels=8, baf_hidden=8,
    samples=3, train_samples=2)
FUSION_KW = {"attfuse": {"heads": 2}, "v2vnet": {"rounds": 2}}
# peers a few metres and a fraction of a radian from the ego: their 64 m x 64 m views overlap its own
POSES = [[(0.0, 0.0, 0.0), (6.0, -4.0, 0.3), (-10.0, 8.0, -0.5)],
         [(0.0, 0.0, 0.0), (-8.0, 2.0, 2.0), (12.0, 6.0, 0.2)]]


def _tvb() -> TVB:
    torch.manual_seed(0)
    return TVB.from_config(TINY).eval()


def _coop(name: str, tvb: TVB | None = None) -> CooperativeTVB:
    torch.manual_seed(1)
    return CooperativeTVB.from_tvb(tvb or _tvb(), name, **FUSION_KW.get(name, {})).eval()


def _group_batch(seed: int = 0, agents: int = 3, targets: bool = False) -> dict[str, torch.Tensor]:
    """B = 2 groups of `agents` CAVs with the demo scenario's rig, every agent present."""
    cams = load_scenario(ROOT / "scenarios" / "intersection.yaml").cameras
    rig = CameraRig.from_config(cams)
    k = torch.tensor(rig.K, dtype=torch.float32)
    k[:, 0] *= IMAGE_HW[1] / cams.width
    k[:, 1] *= IMAGE_HW[0] / cams.height
    g = torch.Generator().manual_seed(seed)
    b, n = 2, rig.count
    out = {"images": torch.rand(b, agents, n, 3, *IMAGE_HW, generator=g),
           "intrinsics": k.expand(b, agents, -1, -1, -1).clone(),
           "cam_to_ego": torch.tensor(rig.cam_to_vehicle, dtype=torch.float32).expand(b, agents, -1, -1, -1).clone(),
           "present": torch.ones(b, agents, dtype=torch.bool),
           "agent_to_ego": torch.tensor(np.array([[pose_matrix(*p) for p in row[:agents]] for row in POSES]),
                                        dtype=torch.float32)}
    if targets:
        out["bev"] = (torch.rand(b, 3, 32, 32, generator=g) > 0.7).float()
        out["visibility"] = (torch.rand(b, 32, 32, generator=g) > 0.2).float()
    return out


def _run(model, batch, seed: int = 7):
    return model(batch, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("name", KNOWN_FEATURE_FUSIONS)
def test_shapes_losses_and_order_invariance(name):
    model = _coop(name)
    batch = _group_batch()
    with torch.no_grad():
        out = _run(model, batch)
        assert out["candidates"].shape == (2, 3, 3, 32, 32)
        assert out["fused"].shape == out["uncertainty"].shape == (2, 3, 32, 32)
        assert all(torch.isfinite(v).all() for v in out.values())
        # the peers (agents 1..) permuted together with everything that belongs to them
        order = torch.tensor([0, 2, 1])
        swapped = {k: v[:, order] for k, v in batch.items()}
        again = _run(model, swapped)
        for key in ("candidates", "fused", "uncertainty"):
            torch.testing.assert_close(again[key], out[key], atol=1e-5, rtol=1e-5)
        model.train()
        trained = _run(model, _group_batch(targets=True))
    assert trained["candidates"].shape == (2, 2, 3, 32, 32)  # train_samples
    assert trained["posterior"].shape == (2, 1, 3, 32, 32) and torch.isfinite(trained["losses"]["total"])


@pytest.mark.parametrize("name", KNOWN_FEATURE_FUSIONS)
def test_absent_slots_are_ignored(name):
    model = _coop(name)
    batch = _group_batch()
    batch["present"][:, 2] = False
    with torch.no_grad():
        out = _run(model, batch)
        junk = {k: v.clone() for k, v in batch.items()}
        junk["images"][:, 2] = float("nan")  # never encoded
        junk["intrinsics"][:, 2] = torch.eye(3) * 3.0
        junk["agent_to_ego"][:, 2] = torch.tensor(pose_matrix(1.0, 2.0, 0.7), dtype=torch.float32)
        other = _run(model, junk)
        fewer = _run(model, {k: v[:, :2] for k, v in batch.items()})
    for key in ("candidates", "fused"):
        assert torch.equal(other[key], out[key])
        torch.testing.assert_close(fewer[key], out[key], atol=1e-5, rtol=1e-5)


def test_ego_alone_with_fcooper_is_the_single_agent_tvb():
    tvb = _tvb()
    model = _coop("fcooper", tvb)
    group = _group_batch(agents=3, targets=True)
    group["present"][:, 1:] = False
    single = {k: group[k][:, 0] for k in ("images", "intrinsics", "cam_to_ego")}
    single |= {k: group[k] for k in ("bev", "visibility")}
    with torch.no_grad():
        want = _run(tvb, single)
        for got in (_run(model, group), _run(model, single)):  # a single-agent batch is an ego alone
            # the same function through two code paths: equal up to the kernels' summation order
            for key in ("candidates", "fused", "uncertainty"):
                torch.testing.assert_close(got[key], want[key], atol=1e-5, rtol=1e-5, msg=key)
            # the posterior path sums in another order: the encoder's x is channels-last, the fused x is not
            torch.testing.assert_close(got["posterior"], want["posterior"], atol=1e-6, rtol=0)
            torch.testing.assert_close(got["losses"]["total"], want["losses"]["total"], atol=1e-6, rtol=1e-6)
    # from_tvb copied the weights: training the copy leaves the original alone
    before = {k: v.clone() for k, v in tvb.state_dict().items()}
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    assert all(torch.equal(v, tvb.state_dict()[k]) for k, v in before.items())


def test_a_few_adam_steps_lower_the_loss():
    model = _coop("attfuse").train()
    batch = _group_batch(seed=3, agents=2, targets=True)
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        loss = _run(model, batch, seed=11)["losses"]["total"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert np.mean(losses[-3:]) < 0.9 * np.mean(losses[:3])


def test_checkpoint_round_trip_and_clear_errors(tmp_path):
    model = _coop("v2vnet")
    path = tmp_path / "coop.pt"
    save(path, model, model.config, {"step": 3})
    back = load(path)
    assert back.kind == "coop_tvb" and isinstance(back.model, CooperativeTVB)
    assert back.extra["fusion"] == {"name": "v2vnet", "kwargs": {"rounds": 2}} and back.extra["step"] == 3
    assert back.model.fusion_net.rounds == 2
    batch = _group_batch()
    with torch.no_grad():
        assert torch.equal(_run(back.model, batch)["fused"], _run(model, batch)["fused"])
    assert isinstance(build_model("coop_tvb", TINY, "disconet"), CooperativeTVB)
    with pytest.raises(ValueError, match="needs its feature fusion named"):
        build_model("coop_tvb", TINY)

    data = torch.load(path, weights_only=True)
    for fusion, message in ((None, "needs its feature fusion named"), ({"name": "magic"}, "unknown feature fusion")):
        data["extra"]["fusion"] = fusion
        torch.save(data, path)
        with pytest.raises(CheckpointError, match=message):
            load(path)


# --- groups in memory and `coperc train --fusion` -------------------------------------------

def test_groups_in_memory(tiny_data):
    # the two CAVs start about 75 m apart: out of the default 70 m range, within 100 m
    alone = GroupsInMemory.load(tiny_data, "train", egos="all")
    assert len(alone) == 4 and not alone.present[:, 1:].any()
    groups = GroupsInMemory.load(tiny_data, "train", egos="all", comm_range_m=100.0)
    assert len(groups) == 4 and groups.max_agents == 5 and len(groups.images) == 4  # each CAV sample stored once
    assert groups.present[:, :2].all() and not groups.present[:, 2:].any()
    batch = groups.batch(torch.arange(3))
    assert batch["images"].shape[:3] == (3, 2, groups.images.shape[1]) and batch["images"].dtype == torch.float32
    assert batch["present"].shape == (3, 2) and batch["agent_to_ego"].shape == (3, 2, 4, 4)
    assert batch["bev"].shape == (3, 3, 32, 32) and batch["visibility"].shape == (3, 32, 32)
    torch.testing.assert_close(batch["agent_to_ego"][:, 0], torch.eye(4).expand(3, 4, 4))
    assert groups.batch(torch.arange(3), trim=False)["images"].shape[1] == 5
    assert len(GroupsInMemory.load(tiny_data, "train", limit=1)) == 1


def test_train_with_fusion_writes_a_coop_checkpoint(tiny_data, tiny_model, tmp_path, capsys):
    doc = {"kind": "tvb", "preset": "tvb", "model": tiny_model, "steps": 2, "batch_size": 2, "val_every": 2,
           "warmup_steps": 1, "threads": 1, "val_samples": 2, "comm_range_m": 100.0}
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump(doc))
    start = tmp_path / "single.pt"
    single = build_model("tvb", ModelConfig.from_dict({**PRESETS["tvb"].to_dict(), **tiny_model}))
    save(start, single, single.config)
    out = tmp_path / "run"
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(out),
                 "--fusion", "fcooper", "--init-from", str(start)]) == 0
    best = load(out / "best.pt")
    assert best.kind == "coop_tvb" and best.extra["fusion"]["name"] == "fcooper"
    assert best.extra["train_config"]["fusion"] == "fcooper" and best.config.bev_height == 32

    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(out),
                 "--fusion", "telepathy"]) == 2
    err = capsys.readouterr().err
    assert "--fusion: unknown feature fusion 'telepathy'" in err and "fcooper" in err
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(out),
                 "--fusion", "attfuse", "--init-from", str(tmp_path / "missing.pt")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


# --- frozen parts: checkpoints over a base, cached features, delayed and lost peers ---------

def test_untrained_attfuse_and_v2vnet_start_near_the_ego_alone():
    # AttFuse's value and output projections start as the identity: an ego alone passes through
    features = torch.randn(2, 1, TINY.embed_dim, 8, 8)
    alone = torch.ones(2, 1, dtype=torch.bool)
    eye = torch.eye(4).expand(2, 1, 4, 4)
    from coperc.geometry import BevGrid
    grid = BevGrid(8, 8, 8.0)
    attfuse = _coop("attfuse").fusion_net
    torch.testing.assert_close(attfuse(features, alone, eye, grid), features[:, 0])
    v2vnet = _coop("v2vnet").fusion_net
    z = torch.sigmoid(v2vnet.gru.gates.bias[:TINY.embed_dim])
    assert float(z.detach().max()) < 0.15   # the update gate starts mostly shut


def test_checkpoint_over_a_base_stores_only_what_changed(tmp_path):
    tvb = _tvb()
    base = tmp_path / "weights" / "tvb.pt"
    save(base, tvb, tvb.config)
    model = _coop("attfuse", tvb)
    with torch.no_grad():
        model.base.head.residual.out.weight.add_(0.5)  # a trained (not frozen) part changes
    path = tmp_path / "run" / "best.pt"
    save(path, model, model.config, frozen_from=base, frozen=["encoder", "prior"])
    stored = torch.load(path, weights_only=True)
    assert not any(k.startswith(("base.encoder.", "base.prior.")) for k in stored["state_dict"])
    assert any(k.startswith("base.head.") for k in stored["state_dict"])
    assert stored["extra"]["base"]["parts"] == ["encoder", "prior"]
    batch = _group_batch()
    with torch.no_grad():
        expected = _run(model, batch)["fused"]
        assert torch.equal(_run(load(path).model, batch)["fused"], expected)
        # copied beside its base (as into coperc/weights/), it still finds it
        copy = base.parent / "coop-attfuse.pt"
        copy.write_bytes(path.read_bytes())
        assert torch.equal(_run(load(copy).model, batch)["fused"], expected)
        # ... and so it does when the base was copied in under another name (a trained TVB
        # becoming coperc/weights/tvb.pt): by its sha256
        shipped = tmp_path / "shipped"
        shipped.mkdir()
        (shipped / "other.pt").write_bytes(b"not this one")
        (shipped / "renamed-tvb.pt").write_bytes(base.read_bytes())
        (shipped / "coop-attfuse.pt").write_bytes(path.read_bytes())
        assert torch.equal(_run(load(shipped / "coop-attfuse.pt").model, batch)["fused"], expected)

    with torch.no_grad():
        tvb.encoder.query.add_(1.0)
    save(base, tvb, tvb.config)                              # the base is retrained: refuse, do not mix
    with pytest.raises(CheckpointError, match="has changed since"):
        load(path)
    base.unlink()
    with pytest.raises(CheckpointError, match="come from .*tvb.pt.*not there"):
        load(path)


def test_cached_features_give_the_same_outputs_as_images(tiny_data):
    groups = GroupsInMemory.load(tiny_data, "train", egos="all", comm_range_m=100.0)
    cfg = dataclasses.replace(TINY, samples=2)
    torch.manual_seed(0)
    model = CooperativeTVB.from_config(cfg, "disconet").eval()
    index = torch.arange(len(groups))
    with torch.no_grad():
        from_images = _run(model, groups.batch(index))["fused"]
        groups.cache_features(model.base.encoder, batch_size=3)
        batch = groups.batch(index)
        assert "images" not in batch and batch["features"].shape[:2] == (len(groups), 2)
        torch.testing.assert_close(_run(model, batch)["fused"], from_images)


def test_delayed_and_lost_peers(tiny_data):
    now = GroupsInMemory.load(tiny_data, "train", egos="all", comm_range_m=100.0)
    late = GroupsInMemory.load(tiny_data, "train", egos="all", comm_range_m=100.0, peer_delay=1)
    assert not now.age.any()
    # train holds frames 0 and 1: at frame 1 each peer is seen as at frame 0; at frame 0 it has no older sample
    has_peer = late.present[:, 1]
    assert has_peer.sum() == 2 and (late.age[has_peer, 1] == 1).all() and (late.age[:, 0] == 0).all()
    for g in torch.nonzero(has_peer).flatten():
        peer_then = late.slots[g, 1]
        assert late.names[g].endswith("000001") and not torch.equal(late.agent_to_ego[g, 1], now.agent_to_ego[g, 1])
        assert peer_then in now.slots[:, 0]                   # the peer's frame-0 sample, pooled once

    lost = now.drop_peers(1.0, torch.Generator().manual_seed(0))
    assert lost.present[:, 0].all() and not lost.present[:, 1:].any() and (lost.slots[:, 1:] == -1).all()
    kept = now.drop_peers(0.0, torch.Generator().manual_seed(0))
    assert torch.equal(kept.present, now.present) and torch.equal(kept.slots, now.slots)


def test_train_with_frozen_parts(tiny_data, frozen_coop_setup, tmp_path):
    config, start, single = frozen_coop_setup
    doc = yaml.safe_load(config.read_text())
    out = tmp_path / "run"
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(out),
                 "--fusion", "attfuse", "--init-from", str(start)]) == 0
    trained = load(out / "best.pt").model
    for part in ("encoder", "prior", "posterior"):       # frozen: BatchNorm statistics included
        for (name, a), b in zip(getattr(trained.base, part).state_dict().items(),
                                getattr(single, part).state_dict().values()):
            assert torch.equal(a, b), f"{part}.{name} changed"
    changed = [not torch.equal(a, b) for a, b in zip(trained.base.decoder.state_dict().values(),
                                                    single.decoder.state_dict().values())]
    assert any(changed)
    assert (out / "best.pt").stat().st_size < start.stat().st_size
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(out),
                 "--fusion", "attfuse", "--init-from", str(start), "--resume"]) == 0

    doc["freeze"] = ["wheels"]
    config.write_text(yaml.safe_dump(doc))
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(tmp_path / "x"),
                 "--fusion", "attfuse", "--init-from", str(start)]) == 2
    doc["freeze"] = ["encoder"]
    config.write_text(yaml.safe_dump(doc))
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(tmp_path / "x"),
                 "--fusion", "attfuse"]) == 2


def test_train_with_channel_augmentation(tiny_data, tiny_model, tmp_path, capsys):
    doc = {"kind": "tvb", "preset": "tvb", "model": tiny_model, "steps": 2, "batch_size": 2, "val_every": 2,
           "warmup_steps": 1, "threads": 1, "val_samples": 2, "comm_range_m": 100.0,
           "augment_delayed": 1.0, "augment_delay": 1, "augment_loss": 0.5}
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump(doc))
    out = tmp_path / "run"
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(out),
                 "--fusion", "disconet"]) == 0
    assert load(out / "best.pt").extra["train_config"]["augment_loss"] == 0.5
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(out)]) == 2
    assert "channel augmentation is for cooperative runs" in capsys.readouterr().err
    doc["augment_loss"] = 1.0
    config.write_text(yaml.safe_dump(doc))
    assert main(["train", "--config", str(config), "--data", str(tiny_data), "--out", str(out),
                 "--fusion", "disconet"]) == 2
    assert "augment_loss in [0, 1)" in capsys.readouterr().err


@pytest.mark.parametrize("fusion", sorted(KNOWN_FEATURE_FUSIONS))
def test_the_shipped_cooperative_weights_load_over_the_shipped_tvb(fusion):
    """What `coperc run` loads by default: each shipped coop-*.pt finds its frozen parts in the
    shipped tvb.pt (by path, name or sha256) and decodes that encoder's features."""
    tvb = load(WEIGHTS_DIR / "tvb.pt").model
    model = load_cooperative(shipped_coop_checkpoint(fusion), fusion, tvb, "tvb.pt")
    assert model.fusion_name == fusion
