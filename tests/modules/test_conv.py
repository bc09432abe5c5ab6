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
