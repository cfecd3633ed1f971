"""TVB and the CVT baseline: planar-flow Jacobians, the KL estimator, ablation shapes, call counts,
overfitting a tiny batch, and checkpoints. Small configs and 48x64 images keep the file fast on CPU."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from coperc.config import load_scenario
from coperc.models import PRESETS, CheckpointError, ModelConfig, build_model, load, save
from coperc.models.cflow import (ConditionalPlanarFlow, LatentEncoder, gaussian_kl, gaussian_log_prob,
                                 gaussian_sample, planar_reparameterise, planar_step)
from coperc.models.baf import BevAttentionFusion
from coperc.models.head import CoarseLatentHead, LatentHead, bilinear_matrix, latent_rows, upsample_rows
from coperc.models.losses import kl_terms
from coperc.models.tvb import spread
from coperc.sim.camera import CameraRig

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "intersection.yaml"
IMAGE_HW = (48, 64)
LOSS_KEYS = {"total", "recon", "kl", "jacobian", "fused_seg", "iou", "kl_estimate"}

# a small TVB: BEV 32x32, query 8x8, latent nets halving it to 1x1, few channels everywhere
SMALL = dataclasses.replace(
    PRESETS["tvb"], bev_height=32, bev_width=32, bev_resolution=2.0,
    backbone_widths=(8, 8, 16, 16), embed_dim=16, heads=2, decoder_channels=(8, 8),
    latent_channels=(8, 8, 8, 8), head_channels=8, baf_hidden=8, samples=5, train_samples=3)
SMALL_CVT = dataclasses.replace(SMALL, query_stride=8, decoder_channels=(8, 8, 8), latent_channels=(8, 8, 8))


def make_batch(batch: int = 2, seed: int = 0, targets: bool = True) -> dict[str, torch.Tensor]:
    """Random images with the scenario's camera rig, K rescaled to IMAGE_HW."""
    cams = load_scenario(SCENARIO).cameras
    rig = CameraRig.from_config(cams)
    k = torch.tensor(rig.K, dtype=torch.float32)
    k[:, 0] *= IMAGE_HW[1] / cams.width
    k[:, 1] *= IMAGE_HW[0] / cams.height
    g = torch.Generator().manual_seed(seed)
    n = rig.count
    out = {"images": torch.rand(batch, n, 3, *IMAGE_HW, generator=g),
           "intrinsics": k[None].expand(batch, -1, -1, -1).clone(),
           "cam_to_ego": torch.tensor(rig.cam_to_vehicle, dtype=torch.float32)[None].expand(batch, -1, -1, -1).clone()}
    if targets:
        out["bev"] = (torch.rand(batch, 3, 32, 32, generator=g) > 0.7).float()
        out["visibility"] = (torch.rand(batch, 32, 32, generator=g) > 0.2).float()
    return out


# --- planar flow ------------------------------------------------------------------------------

def _step_params(d: int, wu: float | None, g: torch.Generator) -> tuple[torch.Tensor, ...]:
    """Random u, w (1, D), b (1, 1) in float64; with `wu`, u is set so that w.u equals it exactly."""
    w = torch.randn(1, d, generator=g, dtype=torch.float64) * 2.0
    u = torch.randn(1, d, generator=g, dtype=torch.float64) * 2.0
    if wu is not None:  # remove u's component along w, then add wu along w
        u = u - (u * w).sum() / (w * w).sum() * w + wu * w / (w * w).sum()
    b = torch.randn(1, 1, generator=g, dtype=torch.float64)
    return u, w, b


ADVERSARIAL_WU = [None, None, None, 0.0, -0.999, -1.0, -1.5, -5.0, -20.0, -50.0, 30.0]


@pytest.mark.parametrize("wu", ADVERSARIAL_WU)
@pytest.mark.parametrize("d", [1, 2, 6])
def test_planar_step_log_det_matches_autograd_jacobian(d, wu):
    g = torch.Generator().manual_seed(1000 * d + (0 if wu is None else int(abs(wu) * 7) + 1))
    for _ in range(3):
        u, w, b = _step_params(d, wu, g)
        z = torch.randn(1, 1, d, generator=g, dtype=torch.float64)
        jac = torch.autograd.functional.jacobian(lambda v: planar_step(v.view(1, 1, d), u, w, b)[0].view(d), z.view(d))
        sign, expected = torch.linalg.slogdet(jac)
        _, log_det = planar_step(z, u, w, b)
        assert sign > 0  # invertible and orientation preserving
        assert torch.isfinite(log_det).all()
        torch.testing.assert_close(log_det.view(()), expected, rtol=1e-6, atol=1e-7)


def test_invertibility_constraint_holds_for_any_parameters():
    g = torch.Generator().manual_seed(3)
    for wu in [-1e4, -100.0, -30.0, -3.0, -1.0, 0.0, 2.0, 100.0]:
        for _ in range(20):
            u, w, _ = _step_params(6, wu, g)
            w_uhat = (w * planar_reparameterise(u, w)).sum()
            # w.u_hat = -1 + softplus(w.u): > -1 whenever that is representable (float64 gives
            # -1 + 1e-22 = -1 exactly), and planar_step's determinant never uses the difference
            expected = -1.0 + torch.nn.functional.softplus(torch.tensor(wu, dtype=torch.float64))
            torch.testing.assert_close(w_uhat, expected, rtol=1e-9, atol=1e-9)
            if wu > -30:
                assert w_uhat > -1.0
    # random (not constructed) parameters, at large scales as well
    for scale in [1e-3, 1.0, 1e3]:
        u = torch.randn(1000, 6, generator=g, dtype=torch.float64) * scale
        w = torch.randn(1000, 6, generator=g, dtype=torch.float64) * scale
        wu = (w * u).sum(-1)
        w_uhat = (w * planar_reparameterise(u, w)).sum(-1)
        ok = wu > -30
        assert (w_uhat[ok] > -1.0).all()
        assert (w_uhat >= -1.0 - 1e-9 * (1 + wu.abs())).all()
        # and the step's determinant stays strictly positive even where w.u is huge and negative
        z = torch.randn(1000, 4, 6, generator=g, dtype=torch.float64)
        _, log_det = planar_step(z, u, w, torch.zeros(1000, 1, dtype=torch.float64))
        assert torch.isfinite(log_det).all()


@pytest.mark.parametrize("steps", [1, 4, 8])
def test_flow_composition_log_det_matches_autograd_jacobian(steps):
    d, cond_dim = 6, 5
    torch.manual_seed(steps)
    flow = ConditionalPlanarFlow(d, steps, cond_dim).double()
    with torch.no_grad():  # random and adversarial parameters: scale the base, push some w.u very negative
        flow.base.normal_(0.0, 1.5)
        flow.amortise.weight.normal_(0.0, 0.5)
        for k in range(0, steps, 2):
            u, w = flow.base[k, :d], flow.base[k, d:2 * d]
            u.copy_(-8.0 * w / w.norm() ** 2 * (k + 1) + 0.1 * torch.randn(d, dtype=torch.float64))
    cond = torch.randn(1, cond_dim, dtype=torch.float64)
    for _ in range(4):
        z0 = torch.randn(1, 1, d, dtype=torch.float64)
        jac = torch.autograd.functional.jacobian(lambda v: flow(v.view(1, 1, d), cond)[0].view(d), z0.view(d))
        sign, expected = torch.linalg.slogdet(jac)
        _, log_det = flow(z0, cond)
        assert sign > 0
        torch.testing.assert_close(log_det.view(()), expected, rtol=1e-6, atol=1e-6)
    zk, log_det = ConditionalPlanarFlow(d, 0, cond_dim).double()(z0, cond)  # K = 0: identity
    assert torch.equal(zk, z0) and torch.equal(log_det, torch.zeros(1, 1, dtype=torch.float64))


def test_single_sample_kl_estimator_agrees_with_analytic_kl_without_flow():
    g = torch.Generator().manual_seed(11)
    b, d, s = 4, 6, 40000
    mu_q, mu_p = torch.randn(b, d, generator=g, dtype=torch.float64), torch.randn(b, d, generator=g, dtype=torch.float64)
    ls_q = 0.5 * torch.randn(b, d, generator=g, dtype=torch.float64)
    ls_p = 0.5 * torch.randn(b, d, generator=g, dtype=torch.float64)
    z0 = gaussian_sample(mu_q, ls_q, s, g)
    kl, jac = kl_terms(z0, z0, torch.zeros(b, s, dtype=torch.float64), mu_q, ls_q, mu_p, ls_p)
    assert kl.shape == (b, s) and torch.equal(jac, torch.zeros_like(jac))
    analytic = gaussian_kl(mu_q, ls_q, mu_p, ls_p)
    stderr = kl.std(dim=1) / s ** 0.5
    assert ((kl.mean(dim=1) - analytic).abs() < 4.0 * stderr).all(), (kl.mean(dim=1), analytic, stderr)
    # the log-density itself against torch.distributions
    ref = torch.distributions.Normal(mu_q[:, None], ls_q.exp()[:, None]).log_prob(z0[:, :7]).sum(-1)
    torch.testing.assert_close(gaussian_log_prob(z0[:, :7], mu_q, ls_q), ref)


# --- shapes of every ablation, train and eval ----------------------------------------------------

ABLATIONS = {
    "default": {},
    "no_recon": {"l1": 0.0},
    "no_kl": {"l2": 0.0, "l3": 0.0},
    "no_flow": {"flow_steps": 0},
    "k1": {"flow_steps": 1},
    "k8": {"flow_steps": 8},
    "n1": {"samples": 1, "train_samples": 1},
    "n30": {"samples": 30},
    "mean_fusion": {"use_baf": False},
    "latent2": {"latent_dim": 2},
    "visibility": {"use_visibility": True, "kl_warmup_steps": 10, "free_nats": 0.5},
    "unet_decoder": {"decoder_over_prior": True},   # the paper's decoder (the preset has CVT's)
    "per_cell_head": {"latent_stride": 1, "baf_per_candidate": True},  # the paper's head and BAF
    "spatial_latent": {"spatial_latent": True, "latent_channels": (8, 8)},  # z per cell of a 4x4 grid
    "spatial_per_cell_head": {"spatial_latent": True, "latent_channels": (8, 8), "latent_stride": 1},
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_tvb_shapes_for_every_ablation(name):
    cfg = dataclasses.replace(SMALL, **ABLATIONS[name])
    torch.manual_seed(0)
    model = build_model("tvb", cfg)
    batch = make_batch()
    model.train()
    out = model(batch, step=3)
    n = cfg.train_samples
    assert out["candidates"].shape == (2, n, 3, 32, 32)
    assert out["fused"].shape == out["uncertainty"].shape == (2, 3, 32, 32)
    assert out["posterior"].shape == (2, 1, 3, 32, 32)
    losses = out["losses"]
    assert set(losses) == LOSS_KEYS and all(v.shape == () and torch.isfinite(v) for v in losses.values())
    if cfg.flow_steps == 0:
        assert losses["jacobian"] == 0
    out["losses"]["total"].backward()
    assert model.encoder.query.grad is not None and torch.isfinite(model.encoder.query.grad).all()
    model.eval()
    with torch.no_grad():
        for samples in (None, 7):
            out = model(make_batch(targets=False), samples=samples)
            n = samples or cfg.samples
            assert set(out) == {"candidates", "fused", "uncertainty"}
            assert out["candidates"].shape == (2, n, 3, 32, 32)
            assert out["fused"].shape == out["uncertainty"].shape == (2, 3, 32, 32)
            assert (out["uncertainty"] >= 0).all()
            if n == 1:
                assert torch.allclose(out["uncertainty"], torch.zeros(()), atol=1e-3)


def test_ablation_weights_enter_the_total_as_documented():
    batch = make_batch()
    for overrides in ({}, {"l1": 0.0}, {"l2": 0.0, "l3": 0.0}, {"flow_steps": 0}):
        cfg = dataclasses.replace(SMALL, **overrides)
        torch.manual_seed(0)
        model = build_model("tvb", cfg).train()
        t = model(batch, generator=torch.Generator().manual_seed(0))["losses"]
        expected = (cfg.l1 * t["recon"] + cfg.l2 * t["kl"] + cfg.l3 * t["jacobian"]
                    + cfg.fused_weight * t["fused_seg"] + cfg.iou_weight * t["iou"])
        torch.testing.assert_close(t["total"], expected)


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_cvt_shapes(mode):
    torch.manual_seed(0)
    model = build_model("cvt", SMALL_CVT).train(mode == "train")
    with torch.set_grad_enabled(mode == "train"):
        out = model(make_batch())
    assert out["candidates"].shape == (2, 1, 3, 32, 32)
    assert out["fused"].shape == out["uncertainty"].shape == (2, 3, 32, 32)
    assert torch.equal(out["uncertainty"], torch.zeros_like(out["uncertainty"]))
    assert set(out["losses"]) == {"total", "fused_seg", "iou"}
    assert all(torch.isfinite(v) for v in out["losses"].values())
    if mode == "train":
        out["losses"]["total"].backward()
    out = model.eval()(make_batch(targets=False))
    assert "losses" not in out and out["fused"].shape == (2, 3, 32, 32)


# --- the per-sample parts against brute-force references ---------------------------------------

def _latent_over_grid(z: torch.Tensor, n: int) -> torch.Tensor:
    """Sample n's latent on the 6 x 4 grid, channel-first, the obvious way: tiled, or a map resized."""
    if z.ndim == 3:
        return z[:, n, :, None, None].expand(-1, -1, 6, 4)
    return F.interpolate(z[:, n].permute(0, 3, 1, 2), size=(6, 4), mode="bilinear", align_corners=False)


@pytest.mark.parametrize("layers", [0, 2])
@pytest.mark.parametrize("latent", ["scene", "map", "coarse_map"])
def test_latent_head_equals_convs_over_features_and_tiled_z(layers, latent):
    torch.manual_seed(0)
    head = LatentHead(in_channels=5, latent_dim=3, hidden=7, layers=layers).double()
    head.chunk = 10   # several cell chunks, one of them partial (6 x 4 = 24 cells)
    features = torch.randn(2, 5, 6, 4, dtype=torch.float64, requires_grad=True)
    # one z per sample, a latent map on the head's grid, or a coarser map the head resizes
    z_shape = {"scene": (2, 4, 3), "map": (2, 4, 6, 4, 3), "coarse_map": (2, 4, 3, 2, 3)}[latent]
    z = torch.randn(z_shape, dtype=torch.float64, requires_grad=True)
    out = head(features, z)
    assert out.shape == (2, 4, 3, 6, 4)
    # reference: the concatenation [features, z over H x W] through 1x1 convs, sample by sample
    weight = torch.cat([head.features.weight, head.latent.weight], dim=1)[..., None, None]
    reference = []
    for n in range(4):
        tiled = _latent_over_grid(z, n)
        h = torch.relu(F.conv2d(torch.cat([features, tiled], dim=1), weight, head.features.bias))
        for layer in head.hidden:
            h = torch.relu(F.conv2d(h, layer.weight[..., None, None], layer.bias))
        reference.append(F.conv2d(h, head.out.weight[..., None, None], head.out.bias))
    reference = torch.stack(reference, dim=1)
    torch.testing.assert_close(out, reference)
    # and the same gradients, for every parameter and both inputs (the in-place ReLUs keep autograd right)
    upstream = torch.randn_like(out)
    inputs = [features, z, *head.parameters()]
    torch.testing.assert_close(torch.autograd.grad(out, inputs, upstream),
                               torch.autograd.grad(reference, inputs, upstream))


def test_spread_is_the_population_std_of_the_candidates():
    probs = torch.rand(2, 7, 3, 5, 6, dtype=torch.float64)
    torch.testing.assert_close(spread(probs), probs.std(dim=1, correction=0))
    assert torch.equal(spread(probs[:, :1]), torch.zeros(2, 3, 5, 6, dtype=torch.float64))
    # candidates that agree spread by exactly 0 (no cancellation noise), whatever their order
    same = torch.rand(1, 1, 3, 64, 64).expand(1, 30, -1, -1, -1)
    assert torch.equal(spread(same), torch.zeros(1, 3, 64, 64))


def test_baf_matches_a_candidate_by_candidate_reference():
    torch.manual_seed(0)
    module = BevAttentionFusion(hidden=5, kernel=3).double()
    torch.nn.init.normal_(module.out.weight, std=0.3)
    probs = torch.rand(2, 6, 3, 8, 9, dtype=torch.float64)
    fused = module(probs)
    for b in range(2):
        scores = torch.stack([module.score(torch.cat([p.mean(dim=(1, 2)), p.amax(dim=(1, 2))])) for p in probs[b]])
        g = scores.softmax(dim=0)                                    # (N, 1)
        mean = sum(g[n] * probs[b, n] for n in range(6))
        attended = 0.0
        for n in range(6):
            pooled = torch.stack([probs[b, n].mean(dim=0), probs[b, n].max(dim=0).values])[None]
            attended = attended + g[n] * torch.relu(module.spatial(pooled))[0] * probs[b, n]
        expected = torch.logit(mean, eps=1e-6) + module.out(torch.cat([mean, attended])[None])[0]
        torch.testing.assert_close(fused[b], expected)


@pytest.mark.parametrize("size_in,factor", [(1, 4), (3, 2), (8, 4), (5, 8)])
def test_bilinear_matrix_is_interpolates_bilinear_upsampling(size_in, factor):
    v = torch.randn(2, 3, size_in, size_in + 2)
    up = bilinear_matrix(size_in, factor) @ v @ bilinear_matrix(size_in + 2, factor).T
    torch.testing.assert_close(up, F.interpolate(v, scale_factor=factor, mode="bilinear", align_corners=False))


@pytest.mark.parametrize("size_in,factor", [(1, 4), (3, 2), (8, 4), (5, 8), (6, 3)])
def test_upsample_rows_is_the_bilinear_matrix_with_and_without_autograd(size_in, factor):
    v = torch.randn(2, 3, size_in, 7, dtype=torch.float64)
    expected = bilinear_matrix(size_in, factor).double() @ v
    with torch.no_grad():                                     # each phase written in place
        torch.testing.assert_close(upsample_rows(v, factor), expected)
    v.requires_grad_(True)                                    # the phases stacked, for autograd
    torch.testing.assert_close(upsample_rows(v, factor), expected)
    assert torch.autograd.gradcheck(lambda x: upsample_rows(x, factor), (v,))


def test_latent_rows_give_each_cell_its_own_latent_in_row_major_order():
    z = torch.randn(2, 3, 4, 5, 6)                            # (B, N, h, w, D) on the head's own grid
    rows = latent_rows(z, 4, 5)
    assert rows.shape == (2, 3, 20, 6)
    torch.testing.assert_close(rows[:, :, 2 * 5 + 3], z[:, :, 2, 3])
    coarse = latent_rows(z[:, :, ::2, ::2], 4, 6)             # another grid: resized bilinearly
    assert coarse.shape == (2, 3, 24, 6)


def test_coarse_head_is_the_mean_mlp_plus_an_upsampled_residual_per_sample():
    torch.manual_seed(0)
    head = CoarseLatentHead(in_channels=6, latent_dim=3, hidden=8, layers=1, stride=4, grid_hw=(16, 12)).double()
    features = torch.randn(2, 6, 16, 12, dtype=torch.float64, requires_grad=True)
    z = torch.randn(2, 5, 3, dtype=torch.float64)
    fresh = head(features, z)
    assert fresh.shape == (2, 5, 3, 16, 12)
    # a fresh head: the residual's output layer is zero, so every candidate is the mean part
    torch.testing.assert_close(fresh, head.mean(features).expand(-1, 5, -1, -1, -1))
    torch.nn.init.normal_(head.residual.out.weight)
    out = head(features, z)
    coarse = F.avg_pool2d(features, 4)
    residual = head.residual(coarse, z).flatten(0, 1)
    expected = head.mean(features) + F.interpolate(residual, scale_factor=4, mode="bilinear",
                                                   align_corners=False).unflatten(0, (2, 5))
    torch.testing.assert_close(out, expected)
    assert (out[:, 0] - out[:, 1]).abs().amax() > 1e-3           # the samples now differ
    upstream = torch.randn_like(out)
    inputs = [features, *head.parameters()]
    torch.testing.assert_close(torch.autograd.grad(out, inputs, upstream),
                               torch.autograd.grad(expected, inputs, upstream))


def test_a_spatial_latent_cell_moves_only_the_candidates_near_it():
    torch.manual_seed(0)
    head = CoarseLatentHead(in_channels=6, latent_dim=3, hidden=8, layers=1, stride=4, grid_hw=(32, 32)).double()
    torch.nn.init.normal_(head.residual.out.weight)    # a trained residual: it starts at zero
    features = torch.randn(1, 6, 32, 32, dtype=torch.float64)
    z = torch.randn(1, 2, 4, 4, 3, dtype=torch.float64)   # a 4 x 4 latent map, cells of 8 x 8 BEV cells
    moved = z.clone()
    moved[:, :, 0, 0] += 3.0                              # only the top-left latent cell
    diff = (head(features, moved) - head(features, z)).abs()
    # two bilinear steps (4 -> 8 -> 32) spread a latent cell over fewer than 16 rows and columns
    assert diff[..., :8, :8].min() > 0
    assert diff[..., 16:, :].max() == 0 and diff[..., :, 16:].max() == 0


def test_a_spatial_latent_encoder_has_the_pooled_ones_weights_and_mean():
    torch.manual_seed(0)
    pooled, spatial = LatentEncoder(5, (8, 8), 3), LatentEncoder(5, (8, 8), 3, spatial=True)
    torch.nn.init.normal_(pooled.to_gaussian.weight)
    torch.nn.init.normal_(pooled.to_gaussian.bias)
    spatial.load_state_dict(pooled.state_dict())          # same parameters: a pooled TVB starts a spatial one
    x = torch.randn(2, 5, 8, 6)
    _, mu, log_sigma = pooled.eval()(x)
    _, mu_map, log_sigma_map = spatial.eval()(x)
    assert mu.shape == (2, 3) and mu_map.shape == log_sigma_map.shape == (2, 4 * 3 * 3)  # 4 x 3 cells, D = 3
    # a linear layer of the cells' mean is the mean of the layer on each cell
    torch.testing.assert_close(mu_map.view(2, 12, 3).mean(1), mu, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(log_sigma_map.view(2, 12, 3).mean(1), log_sigma, rtol=1e-5, atol=1e-5)


def test_the_flow_on_a_latent_map_is_the_flow_on_each_cell():
    d, cells, cond_dim = 4, 3, 5
    torch.manual_seed(1)
    flow = ConditionalPlanarFlow(d, 4, cond_dim).double()
    with torch.no_grad():
        flow.base.normal_(0.0, 1.5)
        flow.amortise.weight.normal_(0.0, 0.5)
    cond = torch.randn(2, cond_dim, dtype=torch.float64)
    z0 = torch.randn(2, 2, cells * d, dtype=torch.float64)  # (B, S, cells * D), cell-major
    zk, log_det = flow(z0, cond)
    parts = [flow(z0[..., c * d:(c + 1) * d], cond) for c in range(cells)]
    torch.testing.assert_close(zk, torch.cat([p[0] for p in parts], dim=-1))
    torch.testing.assert_close(log_det, sum(p[1] for p in parts))
    # and against autograd: the whole map's Jacobian determinant, one sample
    jac = torch.autograd.functional.jacobian(
        lambda v: flow(v.view(1, 1, -1), cond[:1])[0].view(-1), z0[0, 0])
    torch.testing.assert_close(log_det[0, 0], torch.linalg.slogdet(jac)[1], rtol=1e-6, atol=1e-6)


def test_latent_head_without_latent_takes_no_z():
    head = LatentHead(in_channels=4, latent_dim=0, hidden=8, layers=1)
    assert head(torch.randn(2, 4, 3, 3)).shape == (2, 1, 3, 3, 3)
    with pytest.raises(ValueError, match="latent_dim"):
        head(torch.randn(2, 4, 3, 3), torch.randn(2, 5, 2))
    with pytest.raises(ValueError, match="latent_dim"):
        LatentHead(in_channels=4, latent_dim=2, hidden=8, layers=1)(torch.randn(2, 4, 3, 3))


@pytest.mark.parametrize("stride", [3, 64])
def test_latent_stride_must_be_a_power_of_two_dividing_the_grid(stride):
    with pytest.raises(ValueError, match="latent_stride"):
        dataclasses.replace(SMALL, latent_stride=stride)


def test_per_cell_tvb_starts_a_coarse_one_with_its_candidate_at_z_zero(tmp_path):
    from coperc.train import init_weights
    torch.manual_seed(0)
    per_cell = dataclasses.replace(SMALL, latent_stride=1)
    source = build_model("tvb", per_cell).eval()
    save(tmp_path / "tvb.pt", source, per_cell)
    target = build_model("tvb", SMALL).eval()
    assert isinstance(target.head, CoarseLatentHead) and isinstance(source.head, LatentHead)
    init_weights(target, tmp_path / "tvb.pt")
    for name in ("encoder", "prior", "posterior", "flow", "decoder", "fusion"):
        for (key, a), b in zip(getattr(source, name).state_dict().items(), getattr(target, name).state_dict().values()):
            assert torch.equal(a, b), f"{name}.{key}"
    features = torch.randn(1, source.decoder.out_channels, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(target.head(features, torch.randn(1, 4, SMALL.latent_dim)),
                                   source.head(features, torch.zeros(1, 1, SMALL.latent_dim)).expand(-1, 4, -1, -1, -1))


def test_baf_attending_once_matches_a_reference_on_the_weighted_mean():
    torch.manual_seed(0)
    module = BevAttentionFusion(hidden=5, kernel=3, per_candidate=False).double()
    torch.nn.init.normal_(module.out.weight, std=0.3)
    probs = torch.rand(2, 6, 3, 8, 9, dtype=torch.float64)
    fused = module(probs)
    for b in range(2):
        scores = torch.stack([module.score(torch.cat([p.mean(dim=(1, 2)), p.amax(dim=(1, 2))])) for p in probs[b]])
        g = scores.softmax(dim=0)
        mean = sum(g[n] * probs[b, n] for n in range(6))
        s = torch.relu(module.spatial(torch.stack([mean.mean(dim=0), mean.max(dim=0).values])[None]))[0]
        expected = torch.logit(mean, eps=1e-6) + module.out(torch.cat([mean, s * mean])[None])[0]
        torch.testing.assert_close(fused[b], expected)
    # with every candidate valid, the masked path is the unmasked one
    torch.testing.assert_close(module(probs, torch.ones(2, 6, 8, 9, dtype=torch.bool)), fused)


# --- the encoder runs once per frame, whatever N is ----------------------------------------------

@pytest.mark.parametrize("samples", [1, 30])
def test_per_frame_parts_run_once_whatever_n(samples):
    torch.manual_seed(0)
    model = build_model("tvb", SMALL)
    calls: dict[str, int] = {}
    for name in ("encoder", "prior", "posterior", "decoder", "head", "fusion", "flow"):
        getattr(model, name).register_forward_hook(
            lambda module, args, output, name=name: calls.__setitem__(name, calls.get(name, 0) + 1))
    batch = make_batch()
    model.eval()
    with torch.no_grad():
        model(make_batch(targets=False), samples=samples)
    assert calls == {"encoder": 1, "prior": 1, "decoder": 1, "head": 1, "fusion": 1}
    calls.clear()
    model.train()
    model(batch, samples=samples)
    # training adds the posterior path only: the posterior net, the flow, and the head once more
    assert calls == {"encoder": 1, "prior": 1, "decoder": 1, "head": 2, "fusion": 1, "posterior": 1, "flow": 1}


# --- overfitting a fixed tiny batch ----------------------------------------------------------------

# wider than SMALL (a few seconds more) so that 60 steps are enough; the KL is annealed over 1000
# steps so that the posterior's early KL growth does not mask the segmentation losses falling
FIT = {"embed_dim": 32, "head_channels": 16, "kl_warmup_steps": 1000}
FIT_TVB = dataclasses.replace(SMALL, decoder_channels=(16, 16), latent_channels=(16, 16, 16, 16), **FIT)
FIT_CVT = dataclasses.replace(SMALL_CVT, decoder_channels=(16, 16, 16), latent_channels=(16, 16, 16), **FIT)
FIT_CONFIGS = {"tvb": FIT_TVB, "cvt": FIT_CVT,
               "tvb-per-cell": dataclasses.replace(FIT_TVB, latent_stride=1, baf_per_candidate=True)}


@pytest.mark.parametrize("name", list(FIT_CONFIGS))
def test_sixty_adam_steps_overfit_a_tiny_batch(name):
    kind = name.split("-")[0]
    torch.manual_seed(0)
    model = build_model(kind, FIT_CONFIGS[name]).train()
    batch = make_batch(batch=2, seed=5)
    g = torch.Generator().manual_seed(1)  # blobs of 4x4 cells, as fittable from an 8x8 query as from 4x4
    batch["bev"] = (torch.nn.functional.interpolate(torch.rand(2, 3, 8, 8, generator=g), size=(32, 32)) > 0.6).float()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(0)
    history = []
    for step in range(60):
        out = model(batch, step=step, generator=g) if kind == "tvb" else model(batch)
        losses = out["losses"]
        optimiser.zero_grad()
        losses["total"].backward()
        optimiser.step()
        # the segmentation terms only: TVB's KL rises while the posterior starts to carry information,
        # so the total's ratio depends on how fast that happens, which varies between CPUs' kernels
        history.append(sum(losses[k].item() for k in ("fused_seg", "recon") if k in losses))
    start, end = history[0], sum(history[-5:]) / 5
    # measured about 0.43 (TVB) on an Intel Xeon; the threshold leaves room for other machines
    assert end < 0.65 * start, ([round(h, 3) for h in history], {k: round(v.item(), 3) for k, v in losses.items()})


# --- checkpoints -------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["tvb", "cvt"])
def test_checkpoint_round_trip_gives_the_same_outputs(kind, tmp_path):
    torch.manual_seed(0)
    cfg = SMALL if kind == "tvb" else SMALL_CVT
    model = build_model(kind, cfg)
    model.train()
    model(make_batch())  # move BatchNorm's running statistics off their defaults
    model.eval()
    path = tmp_path / "sub" / "model.pt"
    save(path, model, cfg, extra={"step": 12})
    ckpt = load(path)
    assert ckpt.kind == kind and ckpt.config == cfg and ckpt.extra == {"step": 12}
    assert not ckpt.model.training
    batch = make_batch(targets=False, seed=9)
    with torch.no_grad():
        kwargs = (lambda: {"generator": torch.Generator().manual_seed(4)}) if kind == "tvb" else dict
        a, b = model(batch, **kwargs()), ckpt.model(batch, **kwargs())
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_checkpoint_whose_config_does_not_fit_its_weights(tmp_path):
    model = build_model("tvb", SMALL)
    path = tmp_path / "model.pt"
    save(path, model, SMALL)
    data = torch.load(path, weights_only=True)
    data["config"]["head_channels"] = 4  # a valid config, but not these weights
    torch.save(data, path)
    with pytest.raises(CheckpointError, match=r"head\.mean\.features\.weight"):
        load(path)
    data["config"]["head_channels"] = SMALL.head_channels
    data["config"]["flow_steps"] = 2
    torch.save(data, path)
    with pytest.raises(CheckpointError, match=r"flow\.base"):
        load(path)
    data["config"]["flow_steps"] = SMALL.flow_steps
    data["config"]["no_such_knob"] = 1
    torch.save(data, path)
    with pytest.raises(CheckpointError, match="no_such_knob"):
        load(path)
    with pytest.raises(CheckpointError):  # save() refuses a config that is not the model's
        save(path, model, dataclasses.replace(SMALL, head_channels=4))


def test_missing_and_foreign_checkpoint_files(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load(tmp_path / "nope.pt")
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint\n")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load(text)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not a coperc checkpoint"):
        load(other)
    assert isinstance(PRESETS["tvb"], ModelConfig)


def test_the_plain_decoder_reads_the_bev_features_not_the_prior_net():
    model = build_model("tvb", dataclasses.replace(SMALL, decoder_over_prior=False)).eval()
    assert model.decoder.blocks[0].conv[0].in_channels == SMALL.embed_dim
    batch = make_batch(targets=False)
    with torch.no_grad():
        x = model.encoder(batch["images"], batch["intrinsics"], batch["cam_to_ego"])
        out = model.decode(x, {}, samples=2, generator=torch.Generator().manual_seed(0))
        _, mu, log_sigma = model.prior(x)
        z = gaussian_sample(mu, log_sigma, 2, torch.Generator().manual_seed(0))
        assert torch.allclose(out["candidates"], model.head(model.decoder(x), z), atol=1e-6)


def test_new_context_blocks_start_a_trained_tvb_unchanged_and_then_learn(tmp_path):
    """A TVB with decoder context blocks, started from a checkpoint without them, gives the
    source's outputs (the blocks begin as the identity), and the blocks' dilations widen what a
    cell of the decoder's input depends on once their weights move."""
    from coperc.train import init_weights
    torch.manual_seed(0)
    without = dataclasses.replace(SMALL, context_dilations=())
    source = build_model("tvb", without).eval()
    save(tmp_path / "tvb.pt", source, without)
    with_context = dataclasses.replace(SMALL, context_dilations=(1, 2))
    target = build_model("tvb", with_context).eval()
    assert len(target.decoder.context) == 2
    init_weights(target, tmp_path / "tvb.pt")
    x = torch.randn(1, SMALL.embed_dim, 8, 8)  # any sign: fused features need not be >= 0
    with torch.no_grad():
        a = target.decode(x, {}, samples=3, generator=torch.Generator().manual_seed(1))
        b = source.decode(x, {}, samples=3, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a["candidates"], b["candidates"])
    for block in target.decoder.context:  # once trained, each block reaches `dilation` cells further
        torch.nn.init.normal_(block.body[-1].weight)
    probe = x.clone().requires_grad_(True)
    target.decoder.context(probe)[0, :, 0, 0].sum().backward()
    reached = probe.grad[0].abs().sum(0) > 0
    assert reached[3, 3] and not reached[0, 4] and not reached[4, 0]  # a 3x3 at dilation 1, then at 2


def test_a_context_block_appended_to_a_trained_tvb_starts_it_unchanged(tmp_path):
    """A TVB with one context block more than its checkpoint (dilations 1, 2 -> 1, 2, 4) keeps the
    checkpoint's blocks, gets the new one at its identity start, and gives the source's outputs;
    a checkpoint with more blocks than the model is still refused."""
    from coperc.train import TrainConfigError, init_weights
    torch.manual_seed(0)
    two = dataclasses.replace(SMALL, context_dilations=(1, 2))
    source = build_model("tvb", two).eval()
    for block in source.decoder.context:  # trained blocks: not the identity
        torch.nn.init.normal_(block.body[-1].weight, std=0.1)
    save(tmp_path / "tvb.pt", source, two)
    target = build_model("tvb", dataclasses.replace(SMALL, context_dilations=(1, 2, 4))).eval()
    init_weights(target, tmp_path / "tvb.pt")
    torch.testing.assert_close(target.decoder.context[1].body[-1].weight, source.decoder.context[1].body[-1].weight)
    x = torch.randn(1, SMALL.embed_dim, 8, 8)
    with torch.no_grad():
        a = target.decode(x, {}, samples=3, generator=torch.Generator().manual_seed(1))
        b = source.decode(x, {}, samples=3, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a["candidates"], b["candidates"])
    one = build_model("tvb", dataclasses.replace(SMALL, context_dilations=(1,)))
    with pytest.raises(TrainConfigError, match="do not fit"):
        init_weights(one, tmp_path / "tvb.pt")


def test_a_global_layer_added_to_a_trained_tvb_starts_it_unchanged_and_moves_it_once_trained(tmp_path):
    """A dense layer over the stride-16 maps (global_strides) starts as the identity, so a TVB with
    it gives its checkpoint's outputs; with its output layer trained it changes them."""
    from coperc.train import init_weights
    torch.manual_seed(0)
    source = build_model("tvb", SMALL).eval()
    save(tmp_path / "tvb.pt", source, SMALL)
    target = build_model("tvb", dataclasses.replace(SMALL, global_strides=(16,))).eval()
    init_weights(target, tmp_path / "tvb.pt")
    batch = make_batch(1, seed=3, targets=False)
    with torch.no_grad():
        a = target(batch, generator=torch.Generator().manual_seed(1))
        b = source(batch, generator=torch.Generator().manual_seed(1))
        torch.testing.assert_close(a["fused"], b["fused"])
        torch.nn.init.normal_(target.encoder.global_layers[0].proj.weight)
        moved = target(batch, generator=torch.Generator().manual_seed(1))
    assert (moved["fused"] - b["fused"]).abs().amax() > 1e-4
    with pytest.raises(ValueError, match="global_strides"):
        dataclasses.replace(SMALL, global_strides=(12,))


def test_an_image_head_is_added_to_and_dropped_from_a_trained_tvb_without_changing_it(tmp_path):
    """A TVB trained with image supervision starts from a checkpoint without the head (which gets
    the target's own start), and a plain TVB from one with it (the head is left out): the BEV
    outputs stay the source's either way, since inference never runs the head."""
    from coperc.train import init_weights
    torch.manual_seed(0)
    plain_config = SMALL
    aux_config = dataclasses.replace(SMALL, image_depth_weight=0.1, image_class_weight=0.1)
    batch = make_batch(1, seed=3, targets=False)
    for source_config, target_config in ((plain_config, aux_config), (aux_config, plain_config)):
        source = build_model("tvb", source_config).eval()
        save(tmp_path / "source.pt", source, source_config)
        target = build_model("tvb", target_config).eval()
        assert (target.encoder.image_head is None) == (target_config is plain_config)
        init_weights(target, tmp_path / "source.pt")
        with torch.no_grad():
            a = target(batch, generator=torch.Generator().manual_seed(1))
            b = source(batch, generator=torch.Generator().manual_seed(1))
        torch.testing.assert_close(a["fused"], b["fused"])


def test_context_dilations_must_be_positive():
    with pytest.raises(ValueError, match="context_dilations"):
        dataclasses.replace(SMALL, context_dilations=(1, 0))
