import math

import numpy as np
import pytest
import torch
from nsactor.envs.geometry import SCENE_BOUNDS, look_at, voxel_index_to_point
from nsactor.modules.feature_field import FeatureField, FeatureFieldConfig
from nsactor.modules.rendering import (
    gather_pixels,
    pixel_rays,
    ray_box_intersection,
    sample_pdf,
    sample_rays,
    volume_render,
)

NEAR, FAR = 0.1, 4.0


def _uniform_t(n, near=NEAR, far=FAR):
    return torch.linspace(near, far, n + 1, dtype=torch.float64)[:-1].view(1, 1, n)


# ---------------------------------------------------------------------------------------------
# volume_render: analytic cases
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("sigma", [0.3, 2.0])
def test_constant_density_matches_closed_form(sigma):
    n = 4000
    t = _uniform_t(n)
    delta = (FAR - NEAR) / n
    s = torch.full_like(t, sigma)
    vals = torch.ones(1, 1, n, 1, dtype=torch.float64)
    # Finite segment [near, far]: the last interval ends at far.
    out = volume_render(s, vals, t, far_delta=delta)
    torch.testing.assert_close(out.transmittance, torch.exp(-sigma * (t - NEAR)))
    length = FAR - NEAR
    opacity = 1 - math.exp(-sigma * length)
    # E = int_n^f t sigma exp(-sigma (t - n)) dt = n (1 - e) + (1 - e) / sigma - L e, e = exp(-sigma L)
    depth = NEAR * opacity + opacity / sigma - length * math.exp(-sigma * length)
    assert out.weights.sum().item() == pytest.approx(opacity, rel=1e-9)
    assert out.values.item() == pytest.approx(opacity, rel=1e-9)
    assert out.depth.item() == pytest.approx(depth, abs=2 * delta)
    # NeRF's 1e10 last interval makes the background opaque: weights sum to 1 and the remaining
    # mass sits at the last sample, E = n + (1 - e) / sigma.
    out_inf = volume_render(s, vals, t)
    assert out_inf.weights.sum().item() == pytest.approx(1.0, abs=1e-12)
    assert out_inf.depth.item() == pytest.approx(NEAR + opacity / sigma, abs=2 * delta)


def test_empty_space_has_zero_weights():
    t = _uniform_t(64)
    out = volume_render(torch.zeros_like(t), torch.rand(1, 1, 64, 5, dtype=torch.float64), t)
    assert out.weights.abs().max() == 0
    assert out.values.abs().max() == 0 and out.depth.abs().max() == 0
    torch.testing.assert_close(out.transmittance, torch.ones_like(t))


@pytest.mark.parametrize("d", [0.8, 1.37, 3.2])
def test_opaque_slab_gives_its_depth(d):
    n = 1000
    t = _uniform_t(n)
    sigma = torch.where(t >= d, 1e4, 0.0)
    colour = torch.where((t >= d).unsqueeze(-1), torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64), 1.0)
    out = volume_render(sigma, colour, t)
    assert out.depth.item() == pytest.approx(d, abs=(FAR - NEAR) / n + 1e-9)
    torch.testing.assert_close(out.values[0, 0], torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64))
    assert out.transmittance[t > d + 0.01].max() < 1e-10


def test_volume_render_gradients_and_shapes():
    sigma = torch.rand(2, 3, 8, requires_grad=True)
    vals = torch.rand(2, 3, 8, 4, requires_grad=True)
    t = torch.sort(torch.rand(2, 3, 8), -1).values
    out = volume_render(sigma, vals, t)
    assert out.values.shape == (2, 3, 4) and out.depth.shape == (2, 3) and out.weights.shape == (2, 3, 8)
    (out.values.sum() + out.depth.sum()).backward()
    assert sigma.grad.abs().sum() > 0 and vals.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="same shape"):
        volume_render(sigma, vals, t[..., :4])


# ---------------------------------------------------------------------------------------------
# sampling
# ---------------------------------------------------------------------------------------------
def test_sample_pdf_follows_the_weights():
    edges = torch.linspace(0.0, 1.0, 11).expand(1, 1, 11)
    w = torch.zeros(1, 1, 10)
    w[..., 3] = 1.0
    w[..., 7] = 3.0
    g = torch.Generator().manual_seed(0)
    samples = sample_pdf(edges, w, 20000, generator=g)
    assert samples.shape == (1, 1, 20000)
    assert torch.all(samples[..., 1:] >= samples[..., :-1])
    in3 = ((samples >= 0.3) & (samples <= 0.4)).float().mean().item()
    in7 = ((samples >= 0.7) & (samples <= 0.8)).float().mean().item()
    assert in3 == pytest.approx(0.25, abs=0.02) and in7 == pytest.approx(0.75, abs=0.02)
    # Deterministic quantiles also land in the two bins only (up to the 1e-5 floor).
    det = sample_pdf(edges, w, 16, deterministic=True)
    assert torch.all(((det >= 0.3) & (det <= 0.4)) | ((det >= 0.7) & (det <= 0.8)))


def test_sample_pdf_uniform_when_weights_are_zero():
    edges = torch.linspace(2.0, 3.0, 5).expand(4, 5)
    samples = sample_pdf(edges, torch.zeros(4, 4), 4000, generator=torch.Generator().manual_seed(1))
    assert samples.min() >= 2.0 and samples.max() <= 3.0
    assert samples.mean().item() == pytest.approx(2.5, abs=0.02)


def test_ray_box_intersection():
    o = torch.tensor([[[0.2, 0.0, 3.0], [0.2, 0.0, 3.0], [5.0, 5.0, 5.0]]])
    d = torch.tensor([[[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]])
    t0, t1 = ray_box_intersection(o, d, SCENE_BOUNDS, NEAR, FAR)
    torch.testing.assert_close(t0[0, 0], torch.tensor(3.0 - 1.6))
    torch.testing.assert_close(t1[0, 0], torch.tensor(3.0 - 0.6))
    assert t1[0, 1] == t0[0, 1] and t1[0, 2] == t0[0, 2]  # misses: empty segments


# ---------------------------------------------------------------------------------------------
# rays from cameras
# ---------------------------------------------------------------------------------------------
def _camera(eye=(1.2, 0.3, 1.9), target=(0.2, 0.0, 0.9), h=48, w=64):
    K = torch.tensor([[60.0, 0.0, 31.0], [0.0, 55.0, 23.0], [0.0, 0.0, 1.0]])
    E = torch.tensor(look_at(np.array(eye), np.array(target)), dtype=torch.float32)
    return K, E, h, w


def test_principal_point_ray_is_the_optical_axis():
    K, E, _, _ = _camera()  # cx, cy = 31, 23
    # OpenCV-style integer pixel centres: pixel (23, 31) is the principal point.
    o, d = pixel_rays(K[None], E[None], torch.tensor([[23, 31]]), pixel_offset=0.0)
    torch.testing.assert_close(o[0], E[:3, 3])
    torch.testing.assert_close(d[0], E[:3, 2])
    # Default: half-integer pixel centres (our renderer, cx = W/2): pixel (23, 31) is at (31.5, 23.5).
    K_half = K.clone()
    K_half[:2, 2] += 0.5
    _, d_half = pixel_rays(K_half[None], E[None], torch.tensor([[23, 31]]))
    torch.testing.assert_close(d_half[0], E[:3, 2])
    _, d_off = pixel_rays(K_half[None], E[None], torch.tensor([[23, 31]]), pixel_offset=0.0)
    assert (d_off[0] - E[:3, 2]).norm() > 1e-3


def test_pixel_ray_hits_the_environments_back_projected_point():
    from nsactor.envs.sim.rendering import camera_intrinsics, depth_to_points

    h, w = 48, 64
    K = torch.from_numpy(camera_intrinsics(50.0, h, w))
    E = torch.tensor(look_at(np.array([1.5, 0.0, 1.8]), np.array([0.2, 0.0, 0.95])), dtype=torch.float32)
    g = torch.Generator().manual_seed(3)
    o, d, view, yx = sample_rays(K[None], E[None], h, w, 64, generator=g)
    assert o.shape == (64, 3) and d.shape == (64, 3) and view.shape == (64,) and yx.shape == (64, 2)
    assert yx[:, 0].max() < h and yx[:, 1].max() < w and (view == 0).all()
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(64))
    depth = 0.5 + torch.rand(h, w, generator=g)  # z-depth along the optical axis, as the env renders it
    points = torch.from_numpy(depth_to_points(depth.numpy(), K.numpy(), E.numpy()))
    p_world = points[yx[:, 0], yx[:, 1]]
    t = ((p_world - o) * d).sum(-1)  # distance along the unit ray
    torch.testing.assert_close(o + t[:, None] * d, p_world, atol=2e-5, rtol=0)
    assert (t > 0).all()


def test_sample_rays_batched_and_gather():
    K, E, h, w = _camera()
    K2 = torch.stack([K, K * torch.tensor([[1.1, 1, 1], [1, 1.1, 1], [1, 1, 1]])])
    E2 = torch.stack(
        [E, torch.tensor(look_at(np.array([0.0, -1.0, 1.5]), np.array([0.0, 0.0, 1.0])), dtype=torch.float32)]
    )
    KB, EB = torch.stack([K2, K2]), torch.stack([E2, E2])  # [B=2, V=2]
    o, d, view, yx = sample_rays(KB, EB, h, w, 100, generator=torch.Generator().manual_seed(0))
    assert o.shape == (2, 100, 3) and view.shape == (2, 100) and set(view.unique().tolist()) == {0, 1}
    torch.testing.assert_close(o, EB[torch.arange(2)[:, None], view][..., :3, 3])
    # gather: images whose value encodes (view, y, x)
    vv, yy, xx = torch.meshgrid(torch.arange(2), torch.arange(h), torch.arange(w), indexing="ij")
    img = torch.stack([vv, yy, xx], -1).float()  # [V, H, W, 3]
    got = gather_pixels(torch.stack([img, img]), view, yx)
    torch.testing.assert_close(got, torch.cat([view[..., None], yx], -1).float())
    got1 = gather_pixels(img[..., 0], view[0], yx[0])  # [V, H, W] (e.g. depth)
    torch.testing.assert_close(got1, view[0].float())


# ---------------------------------------------------------------------------------------------
# field
# ---------------------------------------------------------------------------------------------
def test_volume_sampling_axis_order_and_outside_zero():
    cfg = FeatureFieldConfig.cpu(in_channels=3, d_feat=4)
    field = FeatureField(cfg)
    D = 10
    idx = torch.stack(torch.meshgrid(*[torch.arange(D, dtype=torch.float32)] * 3, indexing="ij"), 0)
    v = idx[None]  # channel c holds the voxel's index along world axis c
    ijk = np.array([[1, 2, 3], [7, 0, 9], [4, 8, 2]])
    centres = torch.tensor(voxel_index_to_point(ijk, SCENE_BOUNDS, D), dtype=torch.float32)
    outside = torch.tensor([[SCENE_BOUNDS[0] - 0.05, 0.0, 1.0], [0.0, 0.0, SCENE_BOUNDS[5] + 0.2]])
    feat = field.sample_volume(v, torch.cat([centres, outside])[None])[0]
    torch.testing.assert_close(feat[:3], torch.tensor(ijk, dtype=torch.float32), atol=1e-5, rtol=0)
    assert feat[3:].abs().max() == 0
    sigma, rgb, f = field.query(torch.randn(1, 3, D, D, D), outside[None], torch.randn(1, 2, 3))
    assert sigma.abs().max() == 0  # mask_outside_bounds
    assert rgb.shape == (1, 2, 3) and f.shape == (1, 2, 4)


def _cpu_field(**kw):
    torch.manual_seed(0)
    cfg = FeatureFieldConfig.cpu(d_feat=16, **kw)
    return cfg, FeatureField(cfg)


def _front_rays(n, B=1):
    K, E, h, w = _camera()
    o, d, _, _ = sample_rays(
        K[None].expand(B, 1, 3, 3),
        E[None].expand(B, 1, 4, 4),
        h,
        w,
        n,
        generator=torch.Generator().manual_seed(0),
    )
    return o, d


def test_render_shapes_gradients_and_loss():
    cfg, field = _cpu_field()
    B, R = 2, 32
    v = torch.randn(B, cfg.in_channels, 12, 12, 12, requires_grad=True)
    o, d = _front_rays(R, B)
    out = field.train().render(v, o, d, generator=torch.Generator().manual_seed(0))
    for p in ("coarse", "fine"):
        assert out[f"rgb_{p}"].shape == (B, R, 3) and out[f"feat_{p}"].shape == (B, R, 16)
        assert out[f"depth_{p}"].shape == (B, R) and out[f"opacity_{p}"].max() <= 1 + 1e-5
    assert out["t_coarse"].shape[-1] == cfg.n_coarse and out["t_fine"].shape[-1] == cfg.n_fine
    assert torch.all(out["t_fine"][..., 1:] >= out["t_fine"][..., :-1])
    loss, parts = field.reconstruction_loss(out, torch.rand(B, R, 3), torch.randn(B, R, 16))
    want = cfg.lambda_rgb * (parts["rgb_coarse"] + parts["rgb_fine"]) + cfg.lambda_feat * (
        parts["feat_coarse"] + parts["feat_fine"]
    )
    torch.testing.assert_close(loss.detach(), want)
    loss.backward()
    assert v.grad is not None and v.grad.abs().sum() > 0
    assert all(p.grad is not None for p in field.parameters())


def test_render_is_reproducible_and_eval_is_deterministic():
    cfg, field = _cpu_field()
    v = torch.randn(1, cfg.in_channels, 8, 8, 8)
    o, d = _front_rays(8)
    field.train()
    a = field.render(v, o, d, generator=torch.Generator().manual_seed(5))
    b = field.render(v, o, d, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a["rgb_fine"], b["rgb_fine"])
    field.eval()
    with torch.no_grad():
        c, e = field.render(v, o, d), field.render(v, o, d)
    torch.testing.assert_close(c["t_fine"], e["t_fine"])


def test_field_learns_a_tiny_scene():
    # A few steps on fixed rays must reduce the loss (the volume and the MLP are both trained).
    cfg, field = _cpu_field()
    v = torch.zeros(1, cfg.in_channels, 8, 8, 8, requires_grad=True)
    o, d = _front_rays(32)
    target_rgb = torch.rand(1, 32, 3)
    target_feat = torch.randn(1, 32, 16)
    opt = torch.optim.Adam([v, *field.parameters()], lr=3e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(15):
        loss, _ = field.reconstruction_loss(field.render(v, o, d, generator=g), target_rgb, target_feat)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]


def test_presets_and_validation():
    p, c = FeatureFieldConfig.paper(), FeatureFieldConfig.cpu()
    assert (p.in_channels, p.d_hidden, p.n_blocks, p.d_feat) == (128, 512, 5, 512)
    assert (p.n_coarse, p.n_importance, p.n_depth_guided, p.rays_per_step) == (64, 16, 16, 512)
    assert (p.near, p.far, p.depth_std, p.lambda_feat, p.lambda_recon) == (0.1, 4.0, 0.001, 0.01, 0.01)
    assert (c.n_coarse, c.n_importance, c.n_depth_guided, c.rays_per_step, c.d_hidden) == (24, 8, 8, 128, 64)
    with pytest.raises(ValueError, match="near"):
        FeatureFieldConfig(near=2.0, far=1.0)
    with pytest.raises(ValueError, match="density_activation"):
        FeatureFieldConfig(density_activation="exp")
    with pytest.raises(TypeError):
        FeatureFieldConfig.cpu(not_a_field=1)
    field = FeatureField(FeatureFieldConfig.cpu())
    with pytest.raises(ValueError, match="v must be"):
        field.render(torch.zeros(1, 5, 4, 4, 4), torch.zeros(1, 2, 3), torch.ones(1, 2, 3))


def test_renderer_names_are_re_exported_from_feature_field():
    from nsactor.modules import feature_field, rendering

    for name in rendering.__all__:
        assert getattr(feature_field, name) is getattr(rendering, name), name
