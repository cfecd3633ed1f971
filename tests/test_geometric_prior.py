"""The geometric prior of the cross-view encoder: projections into the cameras and attention restricted to them."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from coperc.models.attention import ProjectedCrossViewAttention
from coperc.models.config import PRESETS, ModelConfig
from coperc.models.views import Views, project_to_cameras

F_PX, CX, CY, W, H = 50.0, 64.0, 48.0, 128, 96


def _front_camera(x: float = 1.0, z: float = 1.7, yaw: float = 0.0) -> torch.Tensor:
    """cam_to_ego of a camera at (x, 0, z) looking along yaw (OpenCV axes: x right, y down, z forward)."""
    c, s = math.cos(yaw), math.sin(yaw)
    forward, left, up = torch.tensor([c, s, 0.0]), torch.tensor([-s, c, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    m = torch.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = -left, -up, forward
    m[:3, 3] = torch.tensor([x, 0.0, z])
    return m


def _views(*cams: torch.Tensor) -> Views:
    k = torch.tensor([[F_PX, 0.0, CX], [0.0, F_PX, CY], [0.0, 0.0, 1.0]])
    return Views(k.expand(1, len(cams), 3, 3), torch.stack(cams)[None], (H, W), metres=32.0)


def test_hand_made_points_project_where_the_pinhole_model_says():
    views = _views(_front_camera(), _front_camera(yaw=math.pi))        # front and back
    points = torch.tensor([[11.0, 0.0, 1.7],     # 10 m straight ahead, at camera height: the principal point
                           [11.0, -2.0, 0.7],    # 2 m right, 1 m down at 10 m: u + f/5, v + f/10
                           [6.0, 1.0, 0.0],      # ground, 5 m ahead and 1 m left
                           [-9.0, 0.0, 1.7],     # behind: the back camera's principal point
                           [1.5, 30.0, 0.0]])    # far to the left: outside both images
    pixels, depth, visible = project_to_cameras(points, views)
    front, back = 0, 1
    torch.testing.assert_close(pixels[0, front, 0], torch.tensor([CX, CY]))
    torch.testing.assert_close(pixels[0, front, 1], torch.tensor([CX + F_PX * 0.2, CY + F_PX * 0.1]))
    torch.testing.assert_close(pixels[0, front, 2], torch.tensor([CX - F_PX * 0.2, CY + F_PX * 1.7 / 5.0]))
    torch.testing.assert_close(pixels[0, back, 3], torch.tensor([CX, CY]))
    torch.testing.assert_close(depth[0, front, :4], torch.tensor([10.0, 10.0, 5.0, -10.0]))
    assert visible[0, front].tolist() == [True, True, True, False, False]
    assert visible[0, back].tolist() == [False, False, False, True, False]


def test_projection_agrees_with_the_simulator_camera_model():
    """The rig coperc renders with: a point projected by the model lands on the pixel whose ray passes through it."""
    from coperc.config import load_scenario
    from coperc.sim.camera import CameraRig

    scenario = load_scenario("scenarios/intersection.yaml")
    rig = CameraRig.from_config(scenario.cameras)
    views = Views(torch.from_numpy(rig.K).float()[None], torch.from_numpy(rig.cam_to_vehicle).float()[None],
                  (rig.height, rig.width), metres=32.0)
    rays = torch.from_numpy(rig.pixel_rays()).float()              # (C, H, W, 3) through pixel centres, z = 1
    rows, cols, depth_m = [5, 40, 90], [3, 64, 120], 7.5
    for cam in range(rig.count):
        cam_points = rays[cam, rows, cols] * depth_m               # camera frame
        ego = cam_points @ views.cam_to_ego[0, cam, :3, :3].T + views.cam_to_ego[0, cam, :3, 3]
        pixels, depth, visible = project_to_cameras(ego, views)
        torch.testing.assert_close(pixels[0, cam], torch.tensor([[c + 0.5, r + 0.5] for r, c in zip(rows, cols)]),
                                   atol=1e-3, rtol=0)
        torch.testing.assert_close(depth[0, cam], torch.full((3,), depth_m), atol=1e-4, rtol=0)
        assert bool(visible[0, cam].all())


def _layer(heights: tuple[float, ...] = (0.0,)) -> ProjectedCrossViewAttention:
    torch.manual_seed(0)
    layer = ProjectedCrossViewAttention(dim=16, heads=2, feature_channels=8, mlp_ratio=2, pillar_heights=heights)
    with torch.no_grad():
        layer.height_embed.normal_()
    return layer.eval()


def test_a_query_reads_only_the_features_near_its_projection():
    layer, views = _layer(), _views(_front_camera())
    cells = torch.tensor([[11.0, 0.0], [11.0, 8.0]])               # ahead, and ahead-left
    pixels, _, visible = project_to_cameras(torch.cat([cells, torch.zeros(2, 1)], dim=1), views)
    assert bool(visible.all())
    features = torch.randn(1, 1, 8, H // 4, W // 4)
    x = torch.randn(1, 2, 16)
    with torch.no_grad():
        base = layer(x, features, cells, views)
        far, near = features.clone(), features.clone()
        u, v = pixels[0, 0, 0]                                         # the first cell's projection
        row, col = int(v // 4), int(u // 4)
        near[..., row - 1:row + 2, col - 1:col + 2] += 5.0
        far[..., :, : col - 4] += 5.0                                  # nowhere near the first cell
        changed_far, changed_near = layer(x, far, cells, views), layer(x, near, cells, views)
    torch.testing.assert_close(changed_far[0, 0], base[0, 0])
    assert not torch.allclose(changed_near[0, 0], base[0, 0], atol=1e-3)
    assert not torch.allclose(changed_far[0, 1], base[0, 1], atol=1e-3)   # the left cell looks there


def test_a_cell_no_camera_sees_keeps_its_query_and_gets_finite_gradients():
    layer, views = _layer(), _views(_front_camera())
    cells = torch.tensor([[-20.0, 0.0]])                             # behind the only camera
    x = torch.randn(1, 1, 16, requires_grad=True)
    features = torch.randn(1, 1, 8, H // 4, W // 4, requires_grad=True)
    out = layer(x, features, cells, views)
    kept = x + layer.proj(torch.zeros(1, 1, 16))                     # no key: nothing attended
    reference = layer.norm_out(kept + layer.mlp(layer.norm_mlp(kept)))
    torch.testing.assert_close(out, reference)
    out.sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(features.grad).all()
    assert float(features.grad.abs().sum()) == 0.0


def test_one_softmax_over_cameras_and_heights_matches_a_brute_force_loop():
    layer, views = _layer(heights=(0.0, 1.0)), _views(_front_camera(), _front_camera(yaw=0.6))
    cells = torch.tensor([[12.0, 2.0], [9.0, 6.0], [-30.0, 0.0]])
    x, features = torch.randn(1, 3, 16), torch.randn(1, 2, 8, H // 4, W // 4)
    with torch.no_grad():
        got = layer(x, features, cells, views)
        # the same attention, one cell and one key at a time
        heads, dh = 2, 8
        keys_map, vals_map = layer.key_proj(features[0]), layer.val_proj(features[0])
        cam = layer.cam_embed(views.centres[0] / views.metres)
        outs = []
        for qi, (cx, cy) in enumerate(cells.tolist()):
            logits, values = [], []
            for n in range(2):
                qpos = torch.nn.functional.normalize(layer.bev_embed(cells[qi] / views.metres) - cam[n], dim=-1)
                q = layer.to_q(layer.norm_q(qpos + x[0, qi])) * dh ** -0.5
                for zi, z in enumerate((0.0, 1.0)):
                    pix, _, vis = project_to_cameras(torch.tensor([[cx, cy, z]]), views)
                    if not vis[0, n, 0]:
                        continue
                    g = (pix[0, n] * torch.tensor([2.0 / W, 2.0 / H]) - 1.0).view(1, 1, 1, 2)
                    k = torch.nn.functional.grid_sample(keys_map[n:n + 1], g, align_corners=False).flatten()
                    v = torch.nn.functional.grid_sample(vals_map[n:n + 1], g, align_corners=False).flatten()
                    k = k.view(heads, dh) + layer.height_embed[zi].view(heads, dh)
                    logits.append((q.view(heads, dh) * k).sum(-1))
                    values.append(v.view(heads, dh))
            if logits:
                w = torch.softmax(torch.stack(logits), dim=0)                        # (keys, heads)
                outs.append((w[..., None] * torch.stack(values)).sum(0).flatten())
            else:
                outs.append(torch.zeros(16))
        z = x[0] + layer.proj(torch.stack(outs))
        want = layer.norm_out(z + layer.mlp(layer.norm_mlp(z)))
    torch.testing.assert_close(got[0], want, atol=1e-5, rtol=1e-4)


def test_the_prior_is_a_switch_and_its_settings_are_checked():
    assert PRESETS["tvb"].geometric_prior and not PRESETS["tvb-dense"].geometric_prior
    with pytest.raises(ValueError, match="neck_strides"):
        dataclasses.replace(PRESETS["tvb"], attend_strides=(8,))
    with pytest.raises(ValueError, match="pillar_heights"):
        ModelConfig(pillar_heights=())
    with pytest.raises(ValueError, match="attend_strides"):
        ModelConfig(attend_strides=(2,))


def test_sampling_at_the_projections_matches_grid_sample_including_the_edges():
    from coperc.models.attention import _bilinear_at

    torch.manual_seed(1)
    maps = torch.randn(3, 5, 6, 8)                                   # 3 maps of 6x8 cells for a 96x128 image
    # points anywhere in [0, W] x [0, H], the image's edges and corners among them
    pixels = torch.rand(200, 2) * torch.tensor([float(W), float(H)])
    pixels[:4] = torch.tensor([[0.0, 0.0], [float(W), float(H)], [0.0, float(H)], [3.0, float(H)]])
    which = torch.randint(0, 3, (200,))
    got = _bilinear_at(maps, which, pixels, (H, W))
    grid = (pixels * torch.tensor([2.0 / W, 2.0 / H]) - 1.0).view(200, 1, 1, 2)
    want = torch.nn.functional.grid_sample(maps[which], grid, mode="bilinear", padding_mode="zeros",
                                           align_corners=False).view(200, 5)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_a_batch_gives_each_frame_what_it_gives_alone():
    layer = _layer(heights=(0.0, 1.0))
    first, second = _views(_front_camera(), _front_camera(yaw=0.6)), _views(_front_camera(yaw=2.0), _front_camera())
    both = Views(torch.cat([first.intrinsics, second.intrinsics]), torch.cat([first.cam_to_ego, second.cam_to_ego]),
                 (H, W), metres=32.0)
    cells = torch.tensor([[12.0, 2.0], [9.0, 6.0], [-30.0, 0.0], [-8.0, -9.0]])
    x, features = torch.randn(2, 4, 16), torch.randn(2, 2, 8, H // 4, W // 4)
    with torch.no_grad():
        batched = layer(x, features, cells, both)
        alone = torch.cat([layer(x[:1], features[:1], cells, first), layer(x[1:], features[1:], cells, second)])
    torch.testing.assert_close(batched, alone, atol=1e-5, rtol=1e-5)


def test_the_layer_gradients_agree_with_finite_differences():
    layer = _layer(heights=(0.0, 1.0)).double()
    views = _views(_front_camera(), _front_camera(yaw=0.6))
    views = Views(views.intrinsics.double(), views.cam_to_ego.double(), (H, W), metres=32.0)
    cells = torch.tensor([[12.0, 2.0], [9.0, 6.0], [-30.0, 0.0]], dtype=torch.float64)
    x = torch.randn(1, 3, 16, dtype=torch.float64, requires_grad=True)
    features = torch.randn(1, 2, 8, H // 16, W // 16, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, f: layer(a, f, cells, views), (x, features), atol=1e-5)
