"""Conv3d: oneDNN at batch 1 on the CPU gives the native convolution's outputs and gradients."""

import pytest
import torch
import torch.nn.functional as F
from nsactor.modules import conv as C


@pytest.mark.parametrize("kernel,stride", [(3, 1), (3, 2), (1, 1)])
def test_batch_1_conv3d_equals_the_native_one_with_gradients(kernel, stride):
    torch.manual_seed(0)
    m = C.Conv3d(8, 16, kernel, stride=stride, padding=kernel // 2)
    x = torch.randn(1, 8, 12, 12, 12, requires_grad=True)
    assert C._onednn_at_batch_1(m, x) == (kernel > 1)  # 1x1 kernels keep PyTorch's choice
    y = m(x)
    ref = F.conv3d(x, m.weight, m.bias, stride=stride, padding=kernel // 2)
    assert y.shape == ref.shape and torch.allclose(y, ref, atol=1e-5, rtol=1e-5)
    g = torch.autograd.grad(y.square().sum(), (x, m.weight))
    g_ref = torch.autograd.grad(ref.square().sum(), (x, m.weight))
    for a, b in zip(g, g_ref, strict=True):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)
    xcl = x.detach().contiguous(memory_format=torch.channels_last_3d)  # what the UNet runs in
    assert torch.allclose(m(xcl), ref, atol=1e-5, rtol=1e-5)
    assert not C._onednn_at_batch_1(m, torch.randn(2, 8, 4, 4, 4))  # batches above 1: unchanged
    assert set(m.state_dict()) == {"weight", "bias"}


@pytest.mark.parametrize("channels_last", [True, False])
def test_pointwise_conv3d_equals_the_native_one_with_gradients(channels_last):
    torch.manual_seed(0)
    m = C.PointwiseConv3d(16, 12)
    x = torch.randn(3, 16, 5, 6, 7)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    x.requires_grad_(True)
    y = m(x)
    ref = F.conv3d(x, m.weight, m.bias)
    assert y.shape == ref.shape == (3, 12, 5, 6, 7)
    assert torch.allclose(y, ref, atol=1e-5, rtol=1e-5)
    # the matmul path keeps the volume channels-last (the translation head's next layer reads it as a view)
    assert y.is_contiguous(memory_format=torch.channels_last_3d) == channels_last
    assert C._is_channels_last_3d(x) == channels_last
    g = torch.autograd.grad(y.square().sum(), (x, m.weight, m.bias))
    g_ref = torch.autograd.grad(ref.square().sum(), (x, m.weight, m.bias))
    for a, b in zip(g, g_ref, strict=True):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)
    assert set(m.state_dict()) == {"weight", "bias"} and m.weight.shape == (12, 16, 1, 1, 1)
