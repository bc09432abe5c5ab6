"""``Conv3d``: an ``nn.Conv3d`` that runs oneDNN (MKL-DNN) at batch 1 on the CPU; ``PointwiseConv3d``: a 1x1x1
``nn.Conv3d`` that runs as a channel matmul on channels-last volumes.

PyTorch picks its native im2col convolution over oneDNN for a float32 CPU input with batch 1, a kernel of at most
3 and ``N * C * D * H <= 20480`` ("for some case, native is faster", ``ConvUtils.h``). That is every 3x3(x3) conv of
our encoders when the policy acts (batch 1). Measured on the 2-core host (median of 50, 2 threads): a 3x3x3 conv of
[1, 32, 16^3] took 6.0 ms native and 1.3 ms in oneDNN, [1, 16, 32^3] with stride 2 6.6 ms against 1.6 ms, a 2D 3x3
[1, 64, 16^2] 0.48 against 0.32 ms; 1x1 kernels were as fast or faster native (0.08 against 0.18 ms), so they keep
PyTorch's choice. In the whole policy the tokenizer's many small 2D convs got slower in oneDNN (its reorders: the
branch went from 18 to 28 ms), so only the 3D encoders use this class. The outputs equal the native ones to float32
rounding (a test checks). Batches above 1 already run oneDNN and are unchanged. Same parameters and state-dict keys
as ``nn.Conv3d``.

A 1x1x1 convolution of a channels-last volume goes to PyTorch's native ``slow_conv3d`` (oneDNN is not picked for
1x1 kernels), whose forward and backward convert the memory format and broadcast the bias into a fresh volume. On a
channels-last volume the same convolution is a matmul over the channel axis of a free ``[B, D, H, W, C]`` view.
Measured on the 2-core host at ``[8, 16, 16^3] -> 16`` (forward + backward, one thread, medians of 15 interleaved
calls): 15.6 ms native, 8.6 ms ``mkldnn_convolution``, 1.6 ms as ``F.linear``; in the whole default training step,
where the two translation heads' channel mixes are such convolutions, 360-382 -> 330-339 ms (one thread, three
interleaved runs beside other work). With 8 input channels (the UNets' 1x1x1 output layers) the layer alone read
8.6 ms native against 6.3 ms as a matmul, but the whole step with those layers converted too was not faster (368 / 369
ms, one thread), so they keep ``Conv3d``. The output is channels-last, which is
what the translation head's next layer reads without a copy.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _onednn_at_batch_1(conv: nn.modules.conv._ConvNd, x: torch.Tensor) -> bool:
    return (x.shape[0] == 1 and x.device.type == "cpu" and x.dtype == torch.float32 and not x.is_mkldnn
            and conv.padding_mode == "zeros" and not isinstance(conv.padding, str) and max(conv.kernel_size) > 1
            and torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled)


class Conv3d(nn.Conv3d):
    def _conv_forward(self, input, weight, bias):
        if _onednn_at_batch_1(self, input):
            return torch.mkldnn_convolution(input, weight, bias, self.padding, self.stride, self.dilation, self.groups)
        return super()._conv_forward(input, weight, bias)


def _is_channels_last_3d(x: torch.Tensor) -> bool:
    return x.dim() == 5 and x.is_contiguous(memory_format=torch.channels_last_3d) and not x.is_contiguous()


class PointwiseConv3d(nn.Conv3d):
    """``nn.Conv3d(c_in, c_out, 1)``; on a channels-last input it runs as ``F.linear`` over the channel axis (see the
    module docstring), returning a channels-last output. Other inputs take ``nn.Conv3d``'s path. Same parameters and
    state-dict keys as ``nn.Conv3d``, outputs and gradients equal to float32 rounding (tested)."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__(in_channels, out_channels, 1, bias=bias)

    def _conv_forward(self, input, weight, bias):
        if _is_channels_last_3d(input):
            return F.linear(input.movedim(1, -1), weight.flatten(1), bias).movedim(-1, 1)
        return super()._conv_forward(input, weight, bias)
