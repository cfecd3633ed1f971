"""Feature-level fusion (coperc.models.feature_fusion): masking, invariances, gradients and a tiny fit."""

import numpy as np
import pytest
import torch
from torch import nn

from coperc.models.feature_fusion import (
    KNOWN_FEATURE_FUSIONS,
    AttFuse,
    DiscoNet,
    FCooper,
    FeatureFusion,
    V2VNet,
    build_feature_fusion,
)
from coperc.warp import warp
from coperc.geometry import BevGrid, pose_matrix

torch.set_num_threads(1)

B, A, C = 2, 4, 8
GRID = BevGrid(16, 16, 2.0)
LEARNED = ("attfuse", "v2vnet", "disconet")
# Peers a few metres and a fraction of a radian away: they overlap the ego's 32 m x 32 m view partly.
POSES = [
    [(0.0, 0.0, 0.0), (3.0, -2.0, 0.3), (-5.0, 4.0, -0.5), (1.0, 6.0, 1.0)],
    [(0.0, 0.0, 0.0), (-4.0, 1.0, 2.0), (6.0, 3.0, 0.2), (2.0, -7.0, -1.2)],
]


def _module(name: str) -> FeatureFusion:
    torch.manual_seed(0)
    kw = {"heads": 2} if name == "attfuse" else {}
    return build_feature_fusion(name, C, **kw).eval()


def _scene(seed: int = 1, agents: int = A) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """features (B, agents, C, h, w), present (all True) and agent_to_ego (B, agents, 4, 4) float64."""
    gen = torch.Generator().manual_seed(seed)
    features = torch.randn(B, agents, C, GRID.height, GRID.width, generator=gen)
    present = torch.ones(B, agents, dtype=torch.bool)
    transforms = torch.tensor(np.array([[pose_matrix(*p) for p in row[:agents]] for row in POSES]))
    return features, present, transforms


def _drop(t: torch.Tensor, slot: int) -> torch.Tensor:
    return torch.cat([t[:, :slot], t[:, slot + 1:]], dim=1)


@pytest.mark.parametrize("name", KNOWN_FEATURE_FUSIONS)
def test_shape_finite_and_builder(name: str) -> None:
    module = _module(name)
    assert module.name == name
    features, present, transforms = _scene()
    present[1, 2] = False
    out = module(features, present, transforms, GRID)
    assert out.shape == (B, C, GRID.height, GRID.width) and out.dtype == features.dtype
    assert torch.isfinite(out).all()


def test_builder_rejects_unknown_and_bad_arguments() -> None:
    with pytest.raises(ValueError, match="unknown feature fusion 'cobevt'.*fcooper, attfuse, v2vnet, disconet"):
        build_feature_fusion("cobevt", C)
    with pytest.raises(ValueError, match="heads"):
        AttFuse(C, heads=3)
    with pytest.raises(ValueError, match="rounds"):
        V2VNet(C, rounds=0)
    assert isinstance(build_feature_fusion("disconet", C), DiscoNet)


def test_forward_validates_inputs() -> None:
    module = FCooper()
    features, present, transforms = _scene()
    with pytest.raises(ValueError, match=r"features must be \(B, A, C, h, w\)"):
        module(features[0], present, transforms, GRID)
    with pytest.raises(ValueError, match="present must be"):
        module(features, present[:, :2], transforms, GRID)
    absent_ego = present.clone()
    absent_ego[0, 0] = False
    with pytest.raises(ValueError, match="ego"):
        module(features, absent_ego, transforms, GRID)
    with pytest.raises(ValueError, match="maps must be"):
        module(features, present, transforms, BevGrid(8, 8, 4.0))


def test_features_are_warped_from_the_agent_frame() -> None:
    # A peer 2 m (one cell) ahead: its row i + 1 lands on the ego's row i; the ego's last row is
    # beyond the peer's view, so there the max is the ego's own (very low) value.
    features = torch.full((1, 2, C, GRID.height, GRID.width), -10.0)
    features[0, 1] = torch.randn(C, GRID.height, GRID.width)
    transforms = torch.tensor(np.array([[pose_matrix(0.0, 0.0, 0.0), pose_matrix(2.0, 0.0, 0.0)]]))
    out = FCooper()(features, torch.ones(1, 2, dtype=torch.bool), transforms, GRID)[0]
    torch.testing.assert_close(out[:, :-1], features[0, 1, :, 1:], atol=1e-5, rtol=0)
    assert (out[:, -1] == -10.0).all()


@pytest.mark.parametrize("name", KNOWN_FEATURE_FUSIONS)
def test_invariant_to_the_order_of_non_ego_agents(name: str) -> None:
    module = _module(name)
    features, present, transforms = _scene()
    present[1, 2] = False
    perm = [0, 3, 1, 2]
    out = module(features, present, transforms, GRID)
    permuted = module(features[:, perm], present[:, perm], transforms[:, perm], GRID)
    torch.testing.assert_close(permuted, out, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", KNOWN_FEATURE_FUSIONS)
def test_ego_alone_ignores_padded_slots(name: str) -> None:
    module = _module(name)
    features, _, transforms = _scene()
    present = torch.zeros(B, A, dtype=torch.bool)
    present[:, 0] = True
    big = features.clone()
    big[:, 1:] = 1e4 * torch.randn_like(big[:, 1:])
    nan = features.clone()
    nan[:, 1:] = torch.nan
    zero_poses = transforms.clone()
    zero_poses[:, 1:] = 0.0  # a common padding: all-zero matrices
    out = module(big, present, transforms, GRID)
    assert torch.isfinite(out).all()
    assert torch.equal(module(nan, present, zero_poses, GRID), out)

    ego = features[:, 0]
    with torch.no_grad():
        if isinstance(module, (FCooper, DiscoNet)):
            expected = ego  # the max of one / a softmax over one (weight exactly 1)
        elif isinstance(module, AttFuse):
            expected = module.out(module.value(ego))  # attention to itself alone: the value path
        else:
            assert isinstance(module, V2VNet)
            expected = ego  # no neighbour: zero messages, only the GRU's own dynamics
            for _ in range(module.rounds):
                expected = module.gru(torch.zeros_like(ego), expected)
    if isinstance(module, (FCooper, DiscoNet)):
        assert torch.equal(out, expected)
    else:
        torch.testing.assert_close(out, expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", KNOWN_FEATURE_FUSIONS)
def test_absent_agent_changes_nothing(name: str) -> None:
    module = _module(name)
    features, present, transforms = _scene()
    present[:, 2] = False
    features[:, 2] = 1e3 * torch.randn_like(features[:, 2])
    out = module(features, present, transforms, GRID)
    removed = module(_drop(features, 2), _drop(present, 2), _drop(transforms, 2), GRID)
    torch.testing.assert_close(out, removed, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", KNOWN_FEATURE_FUSIONS)
def test_agent_out_of_view_changes_nothing(name: str) -> None:
    module = _module(name)
    features, present, transforms = _scene()
    transforms[:, 2] = torch.tensor(pose_matrix(1e4, -1e4, 0.7))
    _, valid = warp(features, transforms, GRID)
    assert not valid[:, 2].any() and valid[:, 0].all()
    out = module(features, present, transforms, GRID)
    removed = module(_drop(features, 2), _drop(present, 2), _drop(transforms, 2), GRID)
    torch.testing.assert_close(out, removed, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", LEARNED)
def test_gradients_reach_every_parameter(name: str) -> None:
    module = _module(name).train()
    features, present, transforms = _scene()
    features.requires_grad_(True)
    present[1, 3] = False
    module(features, present, transforms, GRID).square().mean().backward()
    for pname, param in module.named_parameters():
        assert param.grad is not None, pname
        assert torch.isfinite(param.grad).all() and param.grad.abs().sum() > 0, pname
    assert features.grad is not None and (features.grad[1, 3] == 0).all()  # an absent slot gets no gradient


@pytest.mark.parametrize("name", LEARNED)
def test_a_few_adam_steps_lower_the_loss(name: str) -> None:
    module = _module(name).train()
    features, present, transforms = _scene(seed=2)
    present[1, 1] = False
    with torch.no_grad():  # the target: per cell, the max over the agents that see it of channel 0
        target = FCooper()(features, present, transforms, GRID)[:, :1]
    head = nn.Conv2d(C, 1, 1)
    params = list(module.parameters()) + list(head.parameters())
    optimiser = torch.optim.Adam(params, lr=1e-2)
    losses = []
    for _ in range(30):
        optimiser.zero_grad()
        loss = nn.functional.mse_loss(head(module(features, present, transforms, GRID)), target)
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0], losses
