"""Warping into the ego frame and the map-level fusion strategies."""

import numpy as np
import pytest
import torch

from coperc.fusion import (
    AgentMaps,
    AttentionFusion,
    CooperativeBAF,
    EgoOnly,
    FusionInput,
    MaxFusion,
    MeanFusion,
    build_strategies,
)
from coperc.geometry import BevGrid, invert, pose_matrix, transform_points
from coperc.warp import warp, warp_to_ego
from coperc.models.baf import BevAttentionFusion

torch.set_num_threads(1)

GRID = BevGrid(40, 48, 0.5)  # not square, so a swapped H/W or x/y shows
SENDER = pose_matrix(3.2, -1.7, 0.4)
EGO = pose_matrix(-2.1, 1.3, -0.9)


# --- warping --------------------------------------------------------------------------------

def test_single_cell_blobs_land_at_nearest_ego_cell():
    ego_from_sender = invert(EGO) @ SENDER
    centres = GRID.cell_centres()
    blobs, targets = [], []
    for i in range(4, GRID.height - 4):
        for j in range(4, GRID.width - 4):
            world = transform_points(SENDER, centres[i, j][None])          # a known world point
            ego_px = GRID.to_pixels(transform_points(invert(EGO), world))[0]  # (col, row) on the ego grid
            nearest = np.rint(ego_px)
            inside = np.all((nearest >= 3) & (nearest < [GRID.width - 3, GRID.height - 3]))
            # well-conditioned cases only: the point is within 0.3 cell of an ego cell centre, so the
            # bilinear tent peaks there (>= 0.49 against <= 0.3 at any other cell)
            if inside and np.abs(ego_px - nearest).max() < 0.3:
                blobs.append((i, j))
                targets.append((int(nearest[1]), int(nearest[0])))
    assert len(blobs) >= 5
    assert np.allclose(ego_from_sender, invert(EGO) @ SENDER)
    maps = torch.zeros(len(blobs), 1, GRID.height, GRID.width)
    for k, (i, j) in enumerate(blobs):
        maps[k, 0, i, j] = 1.0
    for mode in ("bilinear", "nearest"):
        warped, valid = warp_to_ego(maps, SENDER, EGO, GRID, mode=mode)
        for k, (row, col) in enumerate(targets):
            peak = divmod(int(warped[k, 0].argmax()), GRID.width)
            assert peak == (row, col), (mode, blobs[k])
            assert valid[row, col]


def test_random_map_matches_brute_force_nearest_resampling():
    rng = np.random.default_rng(1)
    maps = torch.from_numpy(rng.random((3, GRID.height, GRID.width)))  # float64
    warped, valid = warp_to_ego(maps, SENDER, EGO, GRID, mode="nearest")
    # brute force: ego cell centre -> world -> sender frame -> sender pixel, nearest cell
    pts = transform_points(invert(SENDER) @ EGO, GRID.cell_centres().reshape(-1, 2))
    px = GRID.to_pixels(pts)  # (col, row), integers at cell centres
    inside = (px[:, 0] > -0.5) & (px[:, 0] < GRID.width - 0.5) & (px[:, 1] > -0.5) & (px[:, 1] < GRID.height - 0.5)
    tie = (np.abs(np.abs(px - np.floor(px)) - 0.5) < 1e-6).any(axis=1)
    assert not tie.any()
    assert 0.2 < inside.mean() < 0.9  # the case is non-trivial: partly overlapping views
    assert np.array_equal(valid.numpy().ravel(), inside)
    cols, rows = np.rint(px[inside]).astype(int).T
    expected = maps.numpy()[:, rows, cols]
    got = warped.numpy().reshape(3, -1)[:, inside]
    assert np.array_equal(got, expected)


def test_identity_returns_input_exactly():
    maps = torch.rand(2, 3, GRID.height, GRID.width)
    warped, valid = warp(maps, torch.eye(4).expand(2, 4, 4), GRID)
    assert torch.equal(warped, maps) and bool(valid.all())
    # the same pose for sender and ego: inv(P) @ P is the identity up to 1e-16
    warped, valid = warp_to_ego(maps, EGO, EGO, GRID)
    assert torch.equal(warped, maps) and valid.shape == (GRID.height, GRID.width) and bool(valid.all())


def test_quarter_turn_is_rot90_counter_clockwise():
    # The sender sits where the ego is, turned +90 deg (to the left). Its forward (+x_s) is the
    # ego's left (+y_e); forward is image up and the vehicle's left is image left, so the
    # sender's up becomes the ego's left: the picture turns counter-clockwise, which is
    # torch.rot90(k=1, dims=(-2, -1)). Cell-wise: ego (i, j) = sender (j, W - 1 - i).
    grid = BevGrid(32, 32, 0.5)
    ego = pose_matrix(5.0, -3.0, 0.7)
    sender = ego @ pose_matrix(0.0, 0.0, np.pi / 2)
    maps = torch.rand(3, 32, 32)
    expected = torch.rot90(maps, 1, dims=(-2, -1))
    near, valid = warp_to_ego(maps, sender, ego, grid, mode="nearest")
    assert torch.equal(near, expected) and bool(valid.all())
    bil, _ = warp_to_ego(maps, sender, ego, grid)
    assert torch.allclose(bil, expected, atol=1e-5)
    # a single cell in the sender's top row (straight ahead of it) lands in the ego's left column
    blob = torch.zeros(1, 32, 32)
    blob[0, 0, 20] = 1.0
    out, _ = warp_to_ego(blob, sender, ego, grid, mode="nearest")
    assert divmod(int(out.argmax()), 32) == (32 - 1 - 20, 0)


def test_valid_mask_of_translated_sender():
    # sender 5 cells ahead and 3 cells to the left of the ego, same heading: an ego cell at x_e
    # is x_e - 5 r in the sender frame, i.e. 5 rows lower (i_s = i + 5), and 3 columns right
    ego = pose_matrix(10.0, 20.0, 0.3)
    r = GRID.resolution
    sender = ego @ pose_matrix(5 * r, 3 * r, 0.0)
    maps = torch.rand(3, GRID.height, GRID.width)
    warped, valid = warp_to_ego(maps, sender, ego, GRID)
    expected_valid = torch.zeros(GRID.height, GRID.width, dtype=torch.bool)
    expected_valid[: GRID.height - 5, : GRID.width - 3] = True  # beyond the sender's grid: behind and right
    assert torch.equal(valid, expected_valid)
    assert torch.allclose(warped[:, : GRID.height - 5, : GRID.width - 3], maps[:, 5:, 3:], atol=1e-5)


def test_batched_warp_matches_per_agent_and_shapes():
    poses = [SENDER, pose_matrix(-4.0, 2.0, 2.5), EGO]
    maps = torch.rand(3, 2, 3, GRID.height, GRID.width)  # (A, N, 3, H, W) candidates
    agent_to_ego = torch.from_numpy(np.stack([invert(EGO) @ p for p in poses]))
    # (A, N, 4, 4) transforms for (A, N, C, H, W) maps
    warped, valid = warp(maps, agent_to_ego[:, None].expand(3, 2, 4, 4), GRID)
    assert warped.shape == maps.shape and valid.shape == (3, 2, GRID.height, GRID.width)
    for a, pose in enumerate(poses):
        one, one_valid = warp_to_ego(maps[a], torch.from_numpy(pose), EGO, GRID)  # torch pose accepted
        assert torch.allclose(warped[a], one, atol=1e-6)
        assert torch.equal(valid[a, 0], one_valid) and torch.equal(valid[a, 1], one_valid)
    assert bool(valid[2].all()) and torch.equal(warped[2], maps[2])  # the ego itself
    with pytest.raises(ValueError, match="agent_to_ego"):
        warp(maps[:, 0], agent_to_ego[:2], GRID)
    with pytest.raises(ValueError, match="maps must be"):
        warp(maps[:, 0, :, :10], agent_to_ego, GRID)


# --- fusion strategies -------------------------------------------------------------------------

H, W = 24, 32


def _probs(*shape, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.sigmoid(2.0 * torch.randn(*shape, generator=g))


def _baf():
    torch.manual_seed(0)
    module = BevAttentionFusion(hidden=8, kernel=3)
    torch.nn.init.normal_(module.out.weight, std=0.2)  # exercise the spatial path, not just the weighted mean
    return module


def _strategies():
    return [EgoOnly(), MeanFusion(), MaxFusion(), AttentionFusion(0.2), CooperativeBAF(_baf())]


def _agents():
    rows = torch.arange(H)[:, None].expand(H, W)
    cols = torch.arange(W)[None, :].expand(H, W)
    return [
        AgentMaps(_probs(3, 3, H, W, seed=1), rows < 16),
        AgentMaps(_probs(3, H, W, seed=2), cols >= 10),                   # a confidence map
        AgentMaps(_probs(5, 3, H, W, seed=3), (rows - 12) ** 2 + (cols - 16) ** 2 < 80),
    ]


@torch.no_grad()
def test_every_strategy_is_invariant_to_agent_order():
    ego = _probs(4, 3, H, W, seed=0)
    agents = _agents()
    for strategy in _strategies():
        a = strategy.fuse(FusionInput(ego, agents))
        b = strategy.fuse(FusionInput(ego, agents[::-1]))
        c = strategy.fuse(FusionInput(ego, [agents[1], agents[2], agents[0]]))
        assert a.shape == (3, H, W), strategy.name
        assert torch.allclose(a, b, atol=1e-6) and torch.allclose(a, c, atol=1e-6), strategy.name
        assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0


@torch.no_grad()
def test_ego_alone_gives_ego_only():
    ego = _probs(4, 3, H, W, seed=0)
    fused = _probs(3, H, W, seed=9)
    for strategy in _strategies():
        out = strategy.fuse(FusionInput(ego))
        if isinstance(strategy, CooperativeBAF):
            # tolerance 1e-5: the masked re-implementation against the module's own forward
            expected = torch.sigmoid(strategy.module(ego[None])[0])
            assert torch.allclose(out, expected, atol=1e-5)
        else:
            assert torch.allclose(out, ego.mean(dim=0), atol=1e-6), strategy.name
            # with the ego's own TVB+BAF map given, that map is the ego's contribution
            assert torch.allclose(strategy.fuse(FusionInput(ego, (), fused)), fused, atol=1e-6), strategy.name


@torch.no_grad()
def test_masked_baf_with_full_masks_is_the_module():
    module = _baf()
    probs = _probs(7, 3, H, W, seed=4)
    expected = module(probs[None])[0]
    got = module(probs[None], torch.ones(1, 7, H, W, dtype=torch.bool))[0]
    assert torch.allclose(got, expected, atol=1e-5)


@torch.no_grad()
def test_masked_baf_fuses_each_candidate_set_of_a_batch_on_its_own():
    module = _baf()
    probs = torch.stack([_probs(5, 3, H, W, seed=6), _probs(5, 3, H, W, seed=7)])
    valid = torch.rand(2, 5, H, W, generator=torch.Generator().manual_seed(8)) > 0.3
    valid[:, 0] = True
    batched = module(probs, valid)
    for b in range(2):
        assert torch.allclose(batched[b], module(probs[b:b + 1], valid[b:b + 1])[0], atol=1e-5)
    # a candidate counts nowhere it is invalid: changing it there changes nothing
    changed = probs.clone()
    changed[:, 1:] = torch.where(valid[:, 1:, None], changed[:, 1:], 1.0 - changed[:, 1:])
    assert torch.allclose(module(changed, valid), batched, atol=1e-5)


@torch.no_grad()
def test_agent_without_valid_cells_changes_nothing():
    ego = _probs(4, 3, H, W, seed=0)
    agents = _agents()
    blind = AgentMaps(_probs(3, 3, H, W, seed=5), torch.zeros(H, W, dtype=torch.bool))
    for strategy in _strategies():
        a = strategy.fuse(FusionInput(ego, agents))
        b = strategy.fuse(FusionInput(ego, agents + [blind]))
        assert torch.allclose(a, b, atol=1e-6), strategy.name


@torch.no_grad()
def test_masked_cells_are_not_background():
    ego = _probs(4, 3, H, W, seed=0)
    half = torch.zeros(H, W, dtype=torch.bool)
    half[:, : W // 2] = True
    peer = _probs(2, 3, H, W, seed=6)
    peer[:, :, :, W // 2:] = 0.0  # what lies outside its view is zero, and must not read as "no vehicle"
    inputs = FusionInput(ego, [AgentMaps(peer, half)])
    ego_only = EgoOnly().fuse(FusionInput(ego))
    for strategy in (MeanFusion(), MaxFusion(), AttentionFusion(0.2)):
        out = strategy.fuse(inputs)
        assert torch.allclose(out[:, :, W // 2:], ego_only[:, :, W // 2:], atol=1e-6), strategy.name
        assert not torch.allclose(out[:, :, : W // 2], ego_only[:, :, : W // 2], atol=1e-3), strategy.name
    # BAF: the same, except within kernel // 2 cells of the view boundary (its final conv mixes neighbours)
    baf = CooperativeBAF(_baf())
    out = baf.fuse(inputs)
    alone = baf.fuse(FusionInput(ego))
    margin = W // 2 + 3 // 2
    assert torch.allclose(out[:, :, margin:], alone[:, :, margin:], atol=1e-5)
    assert not torch.allclose(out[:, :, : W // 2], alone[:, :, : W // 2], atol=1e-3)


@torch.no_grad()
def test_hand_computed_values():
    ego = torch.full((2, 3, H, W), 0.2)
    peer = AgentMaps(torch.full((1, 3, H, W), 0.8), torch.ones(H, W))  # float mask accepted
    inputs = FusionInput(ego, [peer])
    assert torch.allclose(MeanFusion().fuse(inputs), torch.full((3, H, W), 0.5))
    assert torch.allclose(MaxFusion().fuse(inputs), torch.full((3, H, W), 0.8))
    assert torch.allclose(AttentionFusion(0.5).fuse(inputs), torch.full((3, H, W), 0.5))  # equal confidence
    sure = AgentMaps(torch.full((1, 3, H, W), 0.99), torch.ones(H, W))
    assert float(AttentionFusion(0.1).fuse(FusionInput(ego, [sure])).mean()) > 0.9  # the confident one wins
    # an untrained BAF is the g-weighted mean of its candidates. A peer that sent one map meets
    # the ego's own fused map (one each); peers that sent candidates meet the ego's candidates.
    module = BevAttentionFusion(hidden=4, kernel=3)
    out = CooperativeBAF(module).fuse(inputs)
    ego_map = inputs.ego_map()[None]
    assert torch.allclose(out, torch.sigmoid(module(torch.cat([ego_map, peer.probs])[None])[0]), atol=1e-5)
    many = AgentMaps(torch.full((3, 3, H, W), 0.8), torch.ones(H, W))
    out = CooperativeBAF(module).fuse(FusionInput(ego, [many]))
    assert torch.allclose(out, torch.sigmoid(module(torch.cat([ego, many.probs])[None])[0]), atol=1e-5)


def test_input_validation_and_message_helper():
    with pytest.raises(ValueError, match="ego candidates"):
        FusionInput(torch.rand(3, H, W))
    with pytest.raises(ValueError, match="valid mask"):
        AgentMaps(torch.rand(1, 3, H, W), torch.ones(H, W + 1))
    with pytest.raises(ValueError, match="agent 0"):
        FusionInput(torch.rand(2, 3, H, W), [AgentMaps(torch.rand(1, 3, H + 2, W), torch.ones(H + 2, W))])
    grid = BevGrid(H, W, 0.5)
    msg = AgentMaps.from_message(torch.rand(3, H, W), pose_matrix(1.0, 0.0, 0.0), pose_matrix(0.0, 0.0, 0.0), grid)
    assert msg.probs.shape == (1, 3, H, W) and msg.valid.dtype == torch.bool
    assert int((~msg.valid).sum()) == 2 * W  # 1 m ahead = 2 rows at 0.5 m: the bottom 2 rows are unseen


def test_build_strategies():
    module = _baf()
    built = build_strategies(["attention", "ego", "baf", "mean", "max"], module)
    assert [s.name for s in built] == ["attention", "ego", "baf", "mean", "max"]
    assert isinstance(built[2], CooperativeBAF) and built[2].module is module
    with pytest.raises(ValueError, match=r"unknown fusion strategy 'v2vnet'; known: ego, mean, max, baf, attention"):
        build_strategies(["mean", "v2vnet"], module)
    with pytest.raises(ValueError, match="needs a BevAttentionFusion"):
        build_strategies(["baf"], None)
    assert [s.name for s in build_strategies(["ego", "max"], None)] == ["ego", "max"]
