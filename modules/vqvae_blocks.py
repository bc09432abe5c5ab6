"""The conv encoder and decoder of the multi-scale VQVAE (LDM vq-f16 layout, as in VAR's ``models/basic_vae.py``).

:class:`Encoder` maps ``[B, in_channels, H, W]`` to the latent ``[B, z_channels, H/d, W/d]`` and :class:`Decoder` maps
it back. The attribute names of every block are VAR's, which fixes the state-dict keys
(:class:`~nsactor.modules.vqvae.MultiScaleVQVAE` loads VAR's checkpoint with strict key matching).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from einops import rearrange

from .vqvae_config import VQVAEConfig

__all__ = ["Encoder", "Decoder"]


def _group_norm(channels: int, groups: int) -> nn.GroupNorm:
    # eps 1e-6 with affine, as LDM/VAR.
    return nn.GroupNorm(num_groups=groups, num_channels=channels, eps=1e-6, affine=True)


class _ResnetBlock(nn.Module):
    """GroupNorm-SiLU-conv twice with a 1x1 shortcut when the width changes."""

    def __init__(self, in_ch: int, out_ch: int, dropout: float, groups: int) -> None:
        super().__init__()
        self.norm1 = _group_norm(in_ch, groups)
        self.conv1 = nn.Conv2d(in_ch, out_ch, kernel_size=3, padding=1)
        self.norm2 = _group_norm(out_ch, groups)
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.conv2 = nn.Conv2d(out_ch, out_ch, kernel_size=3, padding=1)
        self.nin_shortcut = nn.Conv2d(in_ch, out_ch, kernel_size=1) if in_ch != out_ch else nn.Identity()

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x_BCHW)))
        h = self.conv2(self.dropout(F.silu(self.norm2(h))))
        return self.nin_shortcut(x_BCHW) + h


class _AttnBlock(nn.Module):
    """Single-head spatial self-attention with a residual; q, k, v come from one 1x1 conv (in that order)."""

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.norm = _group_norm(channels, groups)
        self.qkv = nn.Conv2d(channels, 3 * channels, kernel_size=1)
        self.proj_out = nn.Conv2d(channels, channels, kernel_size=1)

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        H, W = x_BCHW.shape[-2:]
        q_BNC, k_BNC, v_BNC = rearrange(self.qkv(self.norm(x_BCHW)), "b (three c) h w -> three b (h w) c", three=3)
        # SDPA's default scale 1/sqrt(C) is VAR's w_ratio = C ** -0.5.
        out_BNC = F.scaled_dot_product_attention(q_BNC, k_BNC, v_BNC)
        return x_BCHW + self.proj_out(rearrange(out_BNC, "b (h w) c -> b c h w", h=H, w=W))


class _Downsample(nn.Module):
    """Stride-2 3x3 conv after padding one pixel right/bottom (LDM's asymmetric padding)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, kernel_size=3, stride=2, padding=0)

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x_BCHW, (0, 1, 0, 1)))


class _Upsample(nn.Module):
    """Nearest 2x upsampling then a 3x3 conv."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, kernel_size=3, padding=1)

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x_BCHW, scale_factor=2, mode="nearest"))


class _Level(nn.Module):
    """One resolution level: ``block`` (resnet blocks), ``attn`` (empty or one per block) and an optional
    ``downsample``/``upsample`` child. The attribute names are VAR's, which fixes the state-dict keys."""

    def __init__(self, blocks: list[nn.Module], attns: list[nn.Module]) -> None:
        super().__init__()
        self.block = nn.ModuleList(blocks)
        self.attn = nn.ModuleList(attns)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        for i, block in enumerate(self.block):
            h = block(h)
            if len(self.attn):
                h = self.attn[i](h)
        return h


class _Mid(nn.Module):
    def __init__(self, channels: int, dropout: float, groups: int, using_mid_sa: bool) -> None:
        super().__init__()
        self.block_1 = _ResnetBlock(channels, channels, dropout, groups)
        self.attn_1 = _AttnBlock(channels, groups) if using_mid_sa else nn.Identity()
        self.block_2 = _ResnetBlock(channels, channels, dropout, groups)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.block_2(self.attn_1(self.block_1(h)))


class Encoder(nn.Module):
    """Conv encoder: image ``[B, in_channels, H, W]`` to latent ``[B, z_channels, H/d, W/d]``."""

    def __init__(self, config: VQVAEConfig) -> None:
        super().__init__()
        c, g = config, config.norm_groups
        n_levels = len(c.ch_mult)
        self.conv_in = nn.Conv2d(c.in_channels, c.ch, kernel_size=3, padding=1)
        in_mult = (1, *c.ch_mult)
        self.down = nn.ModuleList()
        block_in = c.ch
        for level in range(n_levels):
            block_in, block_out = c.ch * in_mult[level], c.ch * c.ch_mult[level]
            blocks, attns = [], []
            for _ in range(c.num_res_blocks):
                blocks.append(_ResnetBlock(block_in, block_out, c.dropout, g))
                block_in = block_out
                if level == n_levels - 1 and c.using_sa:
                    attns.append(_AttnBlock(block_in, g))
            down = _Level(blocks, attns)
            if level != n_levels - 1:
                down.downsample = _Downsample(block_in)
            self.down.append(down)
        self.mid = _Mid(block_in, c.dropout, g, c.using_mid_sa)
        self.norm_out = _group_norm(block_in, g)
        self.conv_out = nn.Conv2d(block_in, c.z_channels, kernel_size=3, padding=1)

    def forward(self, x_BCHW: torch.Tensor) -> torch.Tensor:
        h = self.conv_in(x_BCHW)
        for down in self.down:
            h = down(h)
            if hasattr(down, "downsample"):
                h = down.downsample(h)
        h = self.mid(h)
        return self.conv_out(F.silu(self.norm_out(h)))


class Decoder(nn.Module):
    """Conv decoder: latent ``[B, z_channels, h, w]`` to map ``[B, in_channels, h*d, w*d]`` (unclamped)."""

    def __init__(self, config: VQVAEConfig) -> None:
        super().__init__()
        c, g = config, config.norm_groups
        n_levels = len(c.ch_mult)
        block_in = c.ch * c.ch_mult[-1]
        self.conv_in = nn.Conv2d(c.z_channels, block_in, kernel_size=3, padding=1)
        self.mid = _Mid(block_in, c.dropout, g, c.using_mid_sa)
        levels: list[_Level] = []
        for level in reversed(range(n_levels)):  # built coarse to fine, stored fine to coarse (as LDM)
            block_out = c.ch * c.ch_mult[level]
            blocks, attns = [], []
            for _ in range(c.num_res_blocks + 1):
                blocks.append(_ResnetBlock(block_in, block_out, c.dropout, g))
                block_in = block_out
                if level == n_levels - 1 and c.using_sa:
                    attns.append(_AttnBlock(block_in, g))
            up = _Level(blocks, attns)
            if level != 0:
                up.upsample = _Upsample(block_in)
            levels.append(up)
        self.up = nn.ModuleList(reversed(levels))
        self.norm_out = _group_norm(block_in, g)
        self.conv_out = nn.Conv2d(block_in, c.in_channels, kernel_size=3, padding=1)

    def forward(self, z_BCHW: torch.Tensor) -> torch.Tensor:
        h = self.mid(self.conv_in(z_BCHW))
        for up in reversed(self.up):
            h = up(h)
            if hasattr(up, "upsample"):
                h = up.upsample(h)
        return self.conv_out(F.silu(self.norm_out(h)))

