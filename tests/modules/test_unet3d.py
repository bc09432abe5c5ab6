import pytest
import torch
from nsactor.modules.unet3d import UNet3D, UNet3DConfig


def test_paper_size_shape():
    # 100 -> 50 -> 25 -> 13 and back: the odd 25/13 levels need output_padding 0, the others 1.
    net = UNet3D(UNet3DConfig()).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 10, 100, 100, 100))
    assert out.shape == (1, 128, 100, 100, 100)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("size", [(13, 13, 13), (48, 48, 48), (9, 16, 11)])
def test_small_and_anisotropic_shapes(size):
    net = UNet3D(UNet3DConfig(out_channels=32))
    out = net(torch.randn(2, 10, *size))
    assert out.shape == (2, 32, *size)


def test_gnfactor_parameter_count():
    # GNFactor's layers with channels (8,16,32,64) and a 1x1 head to 128: 293,616 conv weights (its
    # "0.58M" comment is off by 2x) + our GroupNorm affine params (2 * (8+16+16+32+32+64+64+32+16+8)).
    net = UNet3D(UNet3DConfig())
    assert sum(p.numel() for p in net.parameters()) == 293_616 + 2 * 288


@pytest.mark.parametrize("norm", ["group", "none"])
def test_gradients_reach_every_parameter(norm):
    net = UNet3D(UNet3DConfig(out_channels=8, norm=norm))
    x = torch.randn(2, 10, 12, 12, 12, requires_grad=True)
    net(x).square().mean().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_batch_independence_with_group_norm():
    # GroupNorm statistics are per sample: an item's output does not depend on its batch mates.
    net = UNet3D(UNet3DConfig(out_channels=8))
    x = torch.randn(3, 10, 8, 8, 8)
    torch.testing.assert_close(net(x)[:1], net(x[:1]), atol=1e-5, rtol=1e-5)


def test_bad_config_and_input():
    with pytest.raises(ValueError, match="norm_groups"):
        UNet3DConfig(channels=(6, 16, 32, 64))
    with pytest.raises(ValueError, match="norm"):
        UNet3DConfig(norm="batch")
    with pytest.raises(ValueError, match="channels"):
        UNet3DConfig(channels=(8, 16, 32))
    with pytest.raises(ValueError, match=r"\[B, 10"):
        UNet3D(UNet3DConfig())(torch.zeros(1, 3, 8, 8, 8))


@pytest.mark.parametrize("batch", [1, 3])
def test_extra_channels_equal_the_concatenated_input_with_gradients(batch):
    torch.manual_seed(0)
    net = UNet3D(UNet3DConfig(in_channels=10 + 5, channels=(8, 16, 16, 16), out_channels=6, cond_dim=4))
    for p in net.parameters():  # non-zero FiLM, so the condition matters
        torch.nn.init.normal_(p, std=0.2)
    voxels = torch.randn(batch, 10, 8, 8, 8)
    extra = torch.randn(batch, 5, 8, 8, 8, requires_grad=True)
    cond = torch.randn(batch, 4)
    y = net(voxels, cond, extra)
    extra_ref = extra.detach().clone().requires_grad_(True)
    ref = net(torch.cat([voxels, extra_ref], 1), cond)
    torch.testing.assert_close(y, ref, atol=1e-5, rtol=1e-5)
    g = torch.autograd.grad(y.square().sum(), [extra, *net.parameters()])
    g_ref = torch.autograd.grad(ref.square().sum(), [extra_ref, *net.parameters()])
    for a, b in zip(g, g_ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="extra channels"):
        net(voxels, cond, torch.randn(batch, 5, 4, 4, 4))
    with pytest.raises(ValueError, match="expected voxels"):
        net(voxels, cond, torch.randn(batch, 6, 8, 8, 8))


@pytest.mark.parametrize("batch", [1, 3])
def test_pointwise_extra_entry_equals_a_centre_only_kernel_and_trains(batch):
    # extra_kernel=1: the extra channels' 1x1x1 map added to the 3x3x3 conv of the voxels is the 3x3x3 conv over the
    # concatenated input whose kernel is zero outside its centre for those channels
    torch.manual_seed(0)
    cfg = dict(in_channels=10 + 5, channels=(8, 16, 16, 16), out_channels=6, cond_dim=4)
    pw = UNet3D(UNet3DConfig(**cfg, extra_channels=5, extra_kernel=1))
    for p in pw.parameters():
        torch.nn.init.normal_(p, std=0.2)
    ref = UNet3D(UNet3DConfig(**cfg))
    state = {k: v for k, v in pw.state_dict().items() if k != "conv0.extra.weight"}
    w = torch.zeros_like(ref.conv0.conv.weight)
    w[:, :10] = pw.conv0.conv.weight
    w[:, 10:, 1, 1, 1] = pw.conv0.extra.weight[:, :, 0, 0, 0]
    state["conv0.conv.weight"] = w
    ref.load_state_dict(state)
    assert pw.conv0.conv.weight.shape[1] == 10 and pw.conv0.extra.weight.shape[:2] == (8, 5)
    voxels, cond = torch.randn(batch, 10, 8, 8, 8), torch.randn(batch, 4)
    extra = torch.randn(batch, 5, 8, 8, 8, requires_grad=True)
    y = pw(voxels, cond, extra)
    torch.testing.assert_close(y, ref(voxels, cond, extra), atol=1e-5, rtol=1e-5)
    g_extra, g_pw = torch.autograd.grad(y.square().sum(), [extra, pw.conv0.extra.weight])
    assert g_extra.abs().sum() > 0 and g_pw.abs().sum() > 0
    with pytest.raises(ValueError, match="1x1x1 entry"):
        pw(torch.randn(batch, 15, 8, 8, 8), cond)  # the extra channels must arrive as extra
    with pytest.raises(ValueError, match="extra_kernel"):
        UNet3DConfig(**cfg, extra_channels=5, extra_kernel=2)
    with pytest.raises(ValueError, match="extra_channels"):
        UNet3DConfig(**cfg, extra_channels=15, extra_kernel=1)
