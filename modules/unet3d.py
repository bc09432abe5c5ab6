"""Shallow 3D UNet voxel encoder: 10-channel voxel grid -> feature volume ``v`` (GNFactor's encoder).

Structure (GNFactor ``helpers/network_utils.py::MultiLayer3DEncoderShallow``, channels (8, 16, 32, 64),
"0.58M" there): ``conv0`` at full resolution, three stride-2 levels each followed by a stride-1 conv
(100 -> 50 -> 25 -> 13 at D=100), then three ``ConvTranspose3d`` back up with **additive** skips from
the matching encoder level, and a 1x1x1 head to ``out_channels`` (128 in GNFactor and the paper).

Odd sizes: a k3/s2/p1 conv maps ``n -> ceil(n/2)``; the transposed conv (k3/s2/p1) gives ``2m - 1`` and
needs ``output_padding`` 0 or 1 to reach the skip's size. We pass ``output_size=skip.shape`` to the
transposed conv, which picks that padding per call, so any grid size works (100, 64, 48, 13, ...).

Normalization: GroupNorm (or none) instead of GNFactor's InPlaceABN/BatchNorm. NSactor trains with
batches of 1-8 voxel grids (GNFactor: batch 1 per GPU), where BatchNorm's batch statistics are noisy
and differ between training and evaluation; GroupNorm's per-sample statistics behave the same in
both modes and at any batch size.

Memory format: the forward pass runs in ``torch.channels_last_3d`` (2-3x faster fwd+bwd for these
small-channel 3D convs on CPU, measured), so the output has that memory format; shape and values are
unaffected, and ``.contiguous()`` gives the default layout if a consumer needs it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class UNet3DConfig:
    """Configuration of :class:`UNet3D`.

    Args:
        in_channels: input channels (10: PerAct voxel features).
        channels: widths of the 4 resolution levels (GNFactor: (8, 16, 32, 64)).
        out_channels: channels ``C`` of the output volume ``v`` (GNFactor/paper: 128).
        norm: ``"group"`` (GroupNorm) or ``"none"``.
        norm_groups: GroupNorm groups (GNFactor's 2D 'group' norm uses 4); must divide every width.
        negative_slope: LeakyReLU slope (InPlaceABN's default leaky_relu slope is 0.01).
    """

    in_channels: int = 10
    channels: tuple[int, int, int, int] = (8, 16, 32, 64)
    out_channels: int = 128
    norm: str = "group"
    norm_groups: int = 4
    negative_slope: float = 0.01

    def __post_init__(self):
        self.channels = tuple(self.channels)
        if len(self.channels) != 4 or any(not isinstance(c, int) or c < 1 for c in self.channels):
            raise ValueError(f"channels must be 4 positive ints (one per level), got {self.channels!r}")
        if self.in_channels < 1 or self.out_channels < 1:
            raise ValueError(f"in_channels and out_channels must be >= 1, got {self.in_channels}, {self.out_channels}")
        if self.norm not in ("group", "none"):
            raise ValueError(f"norm must be 'group' or 'none', got {self.norm!r}")
        if self.norm == "group" and any(c % self.norm_groups for c in self.channels):
            raise ValueError(f"norm_groups={self.norm_groups} must divide every width in {self.channels}")


def _norm_act(cfg: UNet3DConfig, channels: int) -> nn.Sequential:
    norm = nn.GroupNorm(cfg.norm_groups, channels) if cfg.norm == "group" else nn.Identity()
    return nn.Sequential(norm, nn.LeakyReLU(cfg.negative_slope, inplace=True))


class _ConvNormAct(nn.Sequential):
    def __init__(self, cfg: UNet3DConfig, c_in: int, c_out: int, stride: int = 1):
        # No conv bias when a norm follows (it would be cancelled), as GNFactor's ConvBnReLU3D.
        super().__init__(
            nn.Conv3d(c_in, c_out, 3, stride=stride, padding=1, bias=cfg.norm == "none"),
            *_norm_act(cfg, c_out),
        )


class _UpNormAct(nn.Module):
    def __init__(self, cfg: UNet3DConfig, c_in: int, c_out: int):
        super().__init__()
        self.up = nn.ConvTranspose3d(c_in, c_out, 3, stride=2, padding=1, bias=cfg.norm == "none")
        self.norm_act = _norm_act(cfg, c_out)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        # output_size picks output_padding in {0, 1} so the result matches the skip (odd sizes).
        return skip + self.norm_act(self.up(x, output_size=skip.shape[-3:]))


class UNet3D(nn.Module):
    """GNFactor-style shallow 3D UNet: ``[B, in, D, H, W] -> [B, out, D, H, W]``.

    Args:
        cfg: :class:`UNet3DConfig`.

    Examples:
        >>> net = UNet3D(UNet3DConfig(out_channels=32))
        >>> net(torch.zeros(1, 10, 13, 13, 13)).shape
        torch.Size([1, 32, 13, 13, 13])
    """

    def __init__(self, cfg: UNet3DConfig):
        super().__init__()
        self.cfg = cfg
        c0, c1, c2, c3 = cfg.channels
        # 1. encoder: full resolution, then three stride-2 levels, each followed by a stride-1 conv
        self.conv0 = _ConvNormAct(cfg, cfg.in_channels, c0)
        self.down1 = nn.Sequential(_ConvNormAct(cfg, c0, c1, stride=2), _ConvNormAct(cfg, c1, c1))
        self.down2 = nn.Sequential(_ConvNormAct(cfg, c1, c2, stride=2), _ConvNormAct(cfg, c2, c2))
        self.down3 = nn.Sequential(_ConvNormAct(cfg, c2, c3, stride=2), _ConvNormAct(cfg, c3, c3))
        # 2. decoder: transposed convs with additive skips
        self.up2 = _UpNormAct(cfg, c3, c2)
        self.up1 = _UpNormAct(cfg, c2, c1)
        self.up0 = _UpNormAct(cfg, c1, c0)
        # 3. 1x1x1 head
        self.head = nn.Conv3d(c0, cfg.out_channels, 1)

    def forward(self, voxels_BCDHW: torch.Tensor) -> torch.Tensor:
        if voxels_BCDHW.ndim != 5 or voxels_BCDHW.shape[1] != self.cfg.in_channels:
            raise ValueError(
                f"expected voxels [B, {self.cfg.in_channels}, D, H, W], got shape {tuple(voxels_BCDHW.shape)}"
            )
        if min(voxels_BCDHW.shape[-3:]) < 2:
            raise ValueError(f"spatial size must be >= 2, got {tuple(voxels_BCDHW.shape[-3:])}")
        # channels-last 3D: 2-3x faster fwd+bwd for these small-channel 3D convs on CPU (oneDNN,
        # measured at D=48, B=4); the output keeps that memory format.
        voxels_BCDHW = voxels_BCDHW.contiguous(memory_format=torch.channels_last_3d)
        f0 = self.conv0(voxels_BCDHW)  # c0 @ D      (100)
        f1 = self.down1(f0)  # c1 @ D/2   (50)
        f2 = self.down2(f1)  # c2 @ D/4   (25)
        x = self.down3(f2)  # c3 @ D/8   (13)
        x = self.up2(x, f2)
        x = self.up1(x, f1)
        x = self.up0(x, f0)
        return self.head(x)
