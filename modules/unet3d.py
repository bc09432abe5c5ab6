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

Conditioning (``cond_dim > 0``): FiLM after every normalization, ``x <- norm(x) * (1 + gamma) + beta`` with
``(gamma, beta)`` per layer and channel from one linear map of a condition vector (language + proprio in NSactor),
zero-initialized so the network starts unconditioned. Conditioning every level, not only the output volume, lets the
instruction select features where they are computed (FiLM, Perez et al.; the grounding the previous design lacked:
one FiLM of the 16-channel output volume).

Memory format: the forward pass runs in ``torch.channels_last_3d`` (2-3x faster fwd+bwd for these
small-channel 3D convs on CPU, measured), so the output has that memory format; shape and values are
unaffected, and ``.contiguous()`` gives the default layout if a consumer needs it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .conv import Conv3d, PointwiseConv3d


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
        cond_dim: size of the FiLM condition vector (0: unconditioned, GNFactor's encoder).
        extra_channels: how many of ``in_channels`` arrive as ``forward``'s ``extra`` (features from upstream that
            train, e.g. the coarse level's at every fine voxel); only read when ``extra_kernel`` is 1.
        extra_kernel: how the first layer reads the extra channels: 3 (the 3x3x3 convolution over all input
            channels) or 1 (a 1x1x1 linear map of the extra channels added to the 3x3x3 convolution of the others,
            before the norm: a 27th of its arithmetic for those channels).
    """

    in_channels: int = 10
    channels: tuple[int, int, int, int] = (8, 16, 32, 64)
    out_channels: int = 128
    norm: str = "group"
    norm_groups: int = 4
    negative_slope: float = 0.01
    cond_dim: int = 0
    extra_channels: int = 0
    extra_kernel: int = 3

    def __post_init__(self):
        if not isinstance(self.cond_dim, int) or self.cond_dim < 0:
            raise ValueError(f"cond_dim must be an int >= 0, got {self.cond_dim!r}")
        self.channels = tuple(self.channels)
        if len(self.channels) != 4 or any(not isinstance(c, int) or c < 1 for c in self.channels):
            raise ValueError(f"channels must be 4 positive ints (one per level), got {self.channels!r}")
        if self.in_channels < 1 or self.out_channels < 1:
            raise ValueError(f"in_channels and out_channels must be >= 1, got {self.in_channels}, {self.out_channels}")
        if self.extra_kernel not in (1, 3):
            raise ValueError(f"extra_kernel must be 1 or 3, got {self.extra_kernel!r}")
        if not isinstance(self.extra_channels, int) or not 0 <= self.extra_channels < self.in_channels:
            raise ValueError(f"extra_channels must be an int in [0, in_channels={self.in_channels}), "
                             f"got {self.extra_channels!r}")
        if self.norm not in ("group", "none"):
            raise ValueError(f"norm must be 'group' or 'none', got {self.norm!r}")
        if self.norm == "group" and any(c % self.norm_groups for c in self.channels):
            raise ValueError(f"norm_groups={self.norm_groups} must divide every width in {self.channels}")


class _NormAct(nn.Module):
    """Norm, optional FiLM (``film = (gamma, beta)``, ``[B, C]`` each), LeakyReLU."""

    def __init__(self, cfg: UNet3DConfig, channels: int):
        super().__init__()
        self.norm = nn.GroupNorm(cfg.norm_groups, channels) if cfg.norm == "group" else nn.Identity()
        self.slope = cfg.negative_slope

    def forward(self, x: torch.Tensor, film: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        x = self.norm(x)
        if film is not None:
            gamma, beta = film
            x = torch.addcmul(beta[:, :, None, None, None], x, 1.0 + gamma[:, :, None, None, None])
        return F.leaky_relu(x, self.slope, inplace=True)


class _ConvNormAct(nn.Module):
    def __init__(self, cfg: UNet3DConfig, c_in: int, c_out: int, stride: int = 1, pointwise_extra: int = 0):
        super().__init__()
        # No conv bias when a norm follows (it would be cancelled), as GNFactor's ConvBnReLU3D.
        self.conv = Conv3d(c_in, c_out, 3, stride=stride, padding=1, bias=cfg.norm == "none")
        # pointwise_extra > 0: the extra channels enter through a 1x1x1 map instead of the 3x3x3 kernel
        self.extra = PointwiseConv3d(pointwise_extra, c_out, bias=False) if pointwise_extra else None
        self.norm_act = _NormAct(cfg, c_out)

    def forward(self, x: torch.Tensor, film=None, extra: torch.Tensor | None = None) -> torch.Tensor:
        """``extra``: more input channels after ``x``'s; the conv then runs over the split (see ``UNet3D.forward``),
        or, with a pointwise entry, their 1x1x1 map is added to the conv of ``x``."""
        if extra is None:
            return self.norm_act(self.conv(x), film)
        if self.extra is not None:
            return self.norm_act(self.conv(x) + self.extra(extra), film)
        c, w = x.shape[1], self.conv.weight
        y = self.conv._conv_forward(x, w[:, :c], self.conv.bias) + self.conv._conv_forward(extra, w[:, c:], None)
        return self.norm_act(y, film)


class _UpNormAct(nn.Module):
    def __init__(self, cfg: UNet3DConfig, c_in: int, c_out: int):
        super().__init__()
        self.up = nn.ConvTranspose3d(c_in, c_out, 3, stride=2, padding=1, bias=cfg.norm == "none")
        self.norm_act = _NormAct(cfg, c_out)

    def forward(self, x: torch.Tensor, skip: torch.Tensor, film=None) -> torch.Tensor:
        # output_size picks output_padding in {0, 1} so the result matches the skip (odd sizes).
        return skip + self.norm_act(self.up(x, output_size=skip.shape[-3:]), film)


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
        pointwise = cfg.extra_channels if cfg.extra_kernel == 1 else 0
        self.conv0 = _ConvNormAct(cfg, cfg.in_channels - pointwise, c0, pointwise_extra=pointwise)
        self.down = nn.ModuleList([
            _ConvNormAct(cfg, c0, c1, stride=2), _ConvNormAct(cfg, c1, c1),
            _ConvNormAct(cfg, c1, c2, stride=2), _ConvNormAct(cfg, c2, c2),
            _ConvNormAct(cfg, c2, c3, stride=2), _ConvNormAct(cfg, c3, c3),
        ])
        # 2. decoder: transposed convs with additive skips
        self.up2 = _UpNormAct(cfg, c3, c2)
        self.up1 = _UpNormAct(cfg, c2, c1)
        self.up0 = _UpNormAct(cfg, c1, c0)
        # 3. 1x1x1 head
        self.head = Conv3d(c0, cfg.out_channels, 1)
        # 4. FiLM: one (gamma, beta) pair per normalized layer, from one linear map of the condition
        self._film_widths = [c0, c1, c1, c2, c2, c3, c3, c2, c1, c0]
        self.film = nn.Linear(cfg.cond_dim, 2 * sum(self._film_widths)) if cfg.cond_dim else None
        if self.film is not None:
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)

    def _films(self, cond_BK: torch.Tensor | None) -> list:
        if self.film is None:
            if cond_BK is not None:
                raise ValueError("this UNet3D has cond_dim=0 and takes no condition")
            return [None] * len(self._film_widths)
        if cond_BK is None or cond_BK.ndim != 2 or cond_BK.shape[1] != self.cfg.cond_dim:
            got = None if cond_BK is None else tuple(cond_BK.shape)
            raise ValueError(f"expected a condition [B, {self.cfg.cond_dim}], got {got}")
        out, params = [], self.film(cond_BK)
        o = 0
        for w in self._film_widths:
            out.append((params[:, o:o + w], params[:, o + w:o + 2 * w]))
            o += 2 * w
        return out

    def forward(self, voxels_BCDHW: torch.Tensor, cond_BK: torch.Tensor | None = None,
                extra_BEDHW: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, in, D, H, W] -> [B, out, D, H, W]``.

        ``extra_BEDHW``: more input channels, logically ``cat([voxels, extra], 1)`` (``in_channels`` counts both).
        The first conv then runs as two convolutions over that channel split, so the backward computes input
        gradients only for ``extra`` (features from upstream that train) and not for the voxels (data): the fine
        level's first conv, 27 input channels of which 17 need gradients, went from 23 to 16 ms forward + backward at
        batch 8 (measured). Same parameters, same result to float32 rounding (tested)."""
        c_in = voxels_BCDHW.shape[1] + (0 if extra_BEDHW is None else extra_BEDHW.shape[1])
        if voxels_BCDHW.ndim != 5 or c_in != self.cfg.in_channels:
            got = tuple(voxels_BCDHW.shape) if extra_BEDHW is None else (tuple(voxels_BCDHW.shape),
                                                                       tuple(extra_BEDHW.shape))
            raise ValueError(f"expected voxels [B, {self.cfg.in_channels}, D, H, W] (with the extra channels), "
                             f"got shape {got}")
        if self.conv0.extra is not None and (extra_BEDHW is None or extra_BEDHW.shape[1] != self.cfg.extra_channels):
            got = None if extra_BEDHW is None else tuple(extra_BEDHW.shape)
            raise ValueError(f"this UNet3D reads {self.cfg.extra_channels} extra channels through a 1x1x1 entry "
                             f"(extra_kernel=1); got extra {got}")
        if extra_BEDHW is not None and (extra_BEDHW.shape[0] != voxels_BCDHW.shape[0]
                                        or extra_BEDHW.shape[2:] != voxels_BCDHW.shape[2:]):
            raise ValueError(f"extra channels {tuple(extra_BEDHW.shape)} must match the voxels' batch and grid "
                             f"{tuple(voxels_BCDHW.shape)}")
        if min(voxels_BCDHW.shape[-3:]) < 2:
            raise ValueError(f"spatial size must be >= 2, got {tuple(voxels_BCDHW.shape[-3:])}")
        films = self._films(cond_BK)
        # channels-last 3D: 2-3x faster fwd+bwd for these small-channel 3D convs on CPU (oneDNN,
        # measured at D=48, B=4); the output keeps that memory format.
        x = voxels_BCDHW.contiguous(memory_format=torch.channels_last_3d)
        extra = None if extra_BEDHW is None else extra_BEDHW.contiguous(memory_format=torch.channels_last_3d)
        f0 = self.conv0(x, films[0], extra)  # c0 @ D      (100)
        f1 = self.down[1](self.down[0](f0, films[1]), films[2])  # c1 @ D/2   (50)
        f2 = self.down[3](self.down[2](f1, films[3]), films[4])  # c2 @ D/4   (25)
        x = self.down[5](self.down[4](f2, films[5]), films[6])  # c3 @ D/8   (13)
        d2 = self.up2(x, f2, films[7])
        d1 = self.up1(d2, f1, films[8])
        out = self.head(self.up0(d1, f0, films[9]))
        return out
