"""Multi-scale residual VQVAE: the VAR tokenizer for NSactor's condensed 2D feature maps.

The design follows VAR (Tian et al. 2024, FoundationVision/VAR ``models/vqvae.py``, ``models/quant.py``,
``models/basic_vae.py``): an LDM vq-f16 style conv encoder/decoder around a residual quantizer that
encodes one latent map ``f`` as K token maps of growing size ``pn x pn`` (``patch_nums``). At scale ``k``
the residual ``f - f_hat`` is area-downsampled to ``pn_k``, every vector is replaced by its nearest code,
the code map is bicubic-upsampled back to the latent size, passed through a residual conv ``phi`` and
added to ``f_hat``.

The module and parameter names of :class:`MultiScaleVQVAE` mirror VAR's ``VQVAE`` one for one, so the
public ``vae_ch160v4096z32.pth`` loads with strict key matching (:meth:`MultiScaleVQVAE.from_var_checkpoint`).
The code itself is our own.

:class:`MultiScaleQuantizer` owns the scale schedule and every conversion between token maps and the
transformer's inputs: the hard teacher-forcing input (VAR ``idxBl_to_var_input``), the step-by-step
inference input (VAR ``get_next_autoregressive_input``), a differentiable soft path from per-scale
probabilities (how NSactor's behaviour-cloning loss reaches the transformer) and a straight-through path
from continuous features (how gradients reach a map producer upstream of a frozen tokenizer).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from einops import rearrange

__all__ = [
    "VQVAEConfig",
    "MultiScaleVQVAE",
    "MultiScaleQuantizer",
    "TeacherInput",
    "SoftTeacherInput",
    "CheckpointMismatchError",
    "check_state_dict",
]


# ------------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------------


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass
class VQVAEConfig:
    """Hyperparameters of :class:`MultiScaleVQVAE`.

    The defaults are VAR's released tokenizer ``vae_ch160v4096z32`` (``models/__init__.py::build_vae_var``
    and the LDM vq-f16 ``ddconfig`` hard-coded in VAR's ``models/vqvae.py``) for 256x256 inputs.

    Args:
        vocab_size: Codebook size V (VAR: 4096).
        z_channels: Latent/code channels Cvae (VAR: 32).
        ch: Base conv width of encoder and decoder (VAR: 160).
        ch_mult: Width multiplier per resolution level; the encoder downsamples
            ``len(ch_mult) - 1`` times by 2 (VAR: (1, 1, 2, 2, 4), i.e. 16x).
        num_res_blocks: Resnet blocks per encoder level (the decoder uses one more, as LDM).
        dropout: Dropout inside the resnet blocks.
        beta: Commitment loss weight (VAR: 0.25).
        quant_resi: Residual ratio r of ``phi(h) = (1 - r) h + r conv3x3(h)`` (VAR: 0.5; 0 disables phi).
        share_quant_resi: Number of phi convs shared over the scales: 0 = one per scale, 1 = a single
            shared one, K >= 2 = K convs picked by nearest tick (VAR: 4).
        patch_nums: Token-map side per scale, coarse to fine; the last equals the latent side.
        in_channels: Channels of the input map (VAR: 3, RGB in [-1, 1]).
        using_sa: Self-attention after each resnet block of the lowest-resolution level.
        using_mid_sa: Self-attention in the middle block.
        image_size: Side of the square input map (VAR: 256). Not a VAR field: it makes the
            ``patch_nums[-1] == image_size / downsample`` requirement checkable up front.
        norm_groups: GroupNorm groups (VAR/LDM hard-code 32). Only small CPU configs change it.
    """

    vocab_size: int = 4096
    z_channels: int = 32
    ch: int = 160
    ch_mult: tuple[int, ...] = (1, 1, 2, 2, 4)
    num_res_blocks: int = 2
    dropout: float = 0.0
    beta: float = 0.25
    quant_resi: float = 0.5
    share_quant_resi: int = 4
    patch_nums: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 8, 10, 13, 16)
    in_channels: int = 3
    using_sa: bool = True
    using_mid_sa: bool = True
    image_size: int = 256
    norm_groups: int = 32

    def __post_init__(self) -> None:
        # YAML/JSON hand us lists; the config is hashable-friendly with tuples.
        self.ch_mult = tuple(self.ch_mult)
        self.patch_nums = tuple(self.patch_nums)
        for name in ("vocab_size", "z_channels", "ch", "num_res_blocks", "in_channels", "image_size",
                     "norm_groups"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"VQVAEConfig.{name} must be a positive int, got {value!r}")
        if self.vocab_size < 2:
            raise ValueError(f"VQVAEConfig.vocab_size must be >= 2, got {self.vocab_size}")
        if not _is_int(self.share_quant_resi) or self.share_quant_resi < 0:
            raise ValueError(f"VQVAEConfig.share_quant_resi must be an int >= 0, got {self.share_quant_resi!r}")
        for name in ("using_sa", "using_mid_sa"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"VQVAEConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"VQVAEConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.beta < 0.0:
            raise ValueError(f"VQVAEConfig.beta must be >= 0, got {self.beta}")
        if not 0.0 <= self.quant_resi <= 1.0:
            raise ValueError(f"VQVAEConfig.quant_resi must be in [0, 1], got {self.quant_resi}")
        if len(self.ch_mult) < 1 or not all(_is_int(m) and m >= 1 for m in self.ch_mult):
            raise ValueError(f"VQVAEConfig.ch_mult must be a non-empty tuple of positive ints, got {self.ch_mult}")
        for width in {self.ch * m for m in self.ch_mult}:
            if width % self.norm_groups:
                raise ValueError(
                    f"VQVAEConfig: every level width ch*ch_mult[i] must be divisible by norm_groups="
                    f"{self.norm_groups} (GroupNorm), got width {width} from ch={self.ch}, ch_mult={self.ch_mult}"
                )
        if len(self.patch_nums) < 2:
            # phi selection uses si / (K - 1); VAR never runs with a single scale.
            raise ValueError(f"VQVAEConfig.patch_nums needs at least 2 scales, got {self.patch_nums}")
        if not all(_is_int(p) and p >= 1 for p in self.patch_nums) or any(
            b <= a for a, b in zip(self.patch_nums, self.patch_nums[1:], strict=False)
        ):
            raise ValueError(
                f"VQVAEConfig.patch_nums must be strictly increasing positive ints, got {self.patch_nums}"
            )
        if self.image_size % self.downsample:
            raise ValueError(
                f"VQVAEConfig.image_size={self.image_size} must be divisible by the encoder downsample factor "
                f"2**(len(ch_mult)-1) = {self.downsample}"
            )
        if self.patch_nums[-1] != self.latent_size:
            raise ValueError(
                f"VQVAEConfig.patch_nums[-1]={self.patch_nums[-1]} must equal the latent size image_size / "
                f"2**(len(ch_mult)-1) = {self.image_size} / {self.downsample} = {self.latent_size}"
            )

    @property
    def downsample(self) -> int:
        """Spatial reduction of the encoder (VAR: 2 ** (len(ch_mult) - 1))."""
        return 2 ** (len(self.ch_mult) - 1)

    @property
    def latent_size(self) -> int:
        """Side of the latent map ``f``."""
        return self.image_size // self.downsample

    @property
    def num_tokens(self) -> int:
        """L = sum of pn^2 over scales (680 for VAR's schedule)."""
        return sum(pn * pn for pn in self.patch_nums)

    @classmethod
    def paper(cls) -> VQVAEConfig:
        """VAR's released tokenizer ``vae_ch160v4096z32`` for 256x256 maps (the draft paper's setting)."""
        return cls()

    @classmethod
    def cpu(cls) -> VQVAEConfig:
        """A small tokenizer for 64x64 maps that trains in seconds on two CPU cores.

        8x down (ch_mult has four levels) to an 8x8 latent, six scales (L = 130 tokens), 0.84M parameters.
        Width 16 at full resolution and one resnet block per level keep a training step (batch 8) at
        0.15-0.2 s on the 2-core dev machine; a width-32 variant costs ~4x at the 64x64 level. GroupNorm
        uses 8 groups because VAR's 32 would leave one channel per group at width 16-32, and GroupNorm
        over a single channel erases flat regions (it maps any constant map to zero).
        """
        return cls(
            vocab_size=512, z_channels=16, ch=16, ch_mult=(1, 2, 2, 4), num_res_blocks=1,
            patch_nums=(1, 2, 3, 4, 6, 8), image_size=64, norm_groups=8,
        )

    def to_dict(self) -> dict:
        """Plain-python dict (tuples kept) for checkpoints loaded with ``weights_only=True``."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ------------------------------------------------------------------------------------------------
# Encoder / decoder (LDM vq-f16 layout, as in VAR's basic_vae.py)
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# Quantizer
# ------------------------------------------------------------------------------------------------


class Phi(nn.Conv2d):
    """VAR's residual conv ``phi(h) = (1 - r) h + r conv3x3(h)`` applied to each upsampled code map."""

    def __init__(self, channels: int, resi_ratio: float) -> None:
        super().__init__(channels, channels, kernel_size=3, padding=1)
        self.resi_ratio = resi_ratio

    def forward(self, h_BChw: torch.Tensor) -> torch.Tensor:
        return h_BChw * (1.0 - self.resi_ratio) + super().forward(h_BChw) * self.resi_ratio


def _phi_ticks(k: int) -> np.ndarray:
    # VAR quant.py: ticks in [0, 1] at which each of the K phis sits; K == 4 uses thirds of a slot.
    # The arithmetic (1/3/K, numpy linspace) is kept exactly so exact ties (si/(SN-1) = 2/9, 7/9 for
    # VAR's 10 scales) round the same way and pick the same phi as VAR.
    return np.linspace(1 / 3 / k, 1 - 1 / 3 / k, k) if k == 4 else np.linspace(1 / 2 / k, 1 - 1 / 2 / k, k)


def _nearest_tick(ticks: np.ndarray, ratio: float) -> int:
    return int(np.argmin(np.abs(ticks - ratio)))


class _PhiShared(nn.Module):
    """share_quant_resi == 1: one phi for all scales (keys ``qresi.*``)."""

    def __init__(self, phi: nn.Module) -> None:
        super().__init__()
        self.qresi = phi

    def for_ratio(self, ratio: float) -> nn.Module:
        return self.qresi


class _PhiPartiallyShared(nn.Module):
    """share_quant_resi == K >= 2: K phis, scale si uses the one whose tick is nearest si/(SN-1)."""

    def __init__(self, phis: list[nn.Module]) -> None:
        super().__init__()
        self.qresi_ls = nn.ModuleList(phis)
        self.ticks = _phi_ticks(len(phis))

    def for_ratio(self, ratio: float) -> nn.Module:
        return self.qresi_ls[_nearest_tick(self.ticks, ratio)]


class _PhiNonShared(nn.ModuleList):
    """share_quant_resi == 0: one phi per scale (keys ``0.*, 1.*, ...``)."""

    def __init__(self, phis: list[nn.Module]) -> None:
        super().__init__(phis)
        self.ticks = _phi_ticks(len(phis))

    def for_ratio(self, ratio: float) -> nn.Module:
        return self[_nearest_tick(self.ticks, ratio)]


class TeacherInput(NamedTuple):
    """Token maps and the transformer's teacher-forcing input built from them."""

    indices: list[torch.Tensor]  # per scale, int64 [B, pn, pn]
    x_BLCv_wo_first_l: torch.Tensor  # float [B, L - pn0^2, Cvae]
    f_hat_BChw: torch.Tensor  # float [B, Cvae, H, W], the full-resolution reconstruction of f


class SoftTeacherInput(NamedTuple):
    x_BLCv_wo_first_l: torch.Tensor  # float [B, L - pn0^2, Cvae]
    f_hat_BChw: torch.Tensor  # float [B, Cvae, H, W]


class MultiScaleQuantizer(nn.Module):
    """Residual multi-scale vector quantizer (VAR ``VectorQuantizer2``).

    State-dict keys: ``embedding.weight`` [V, Cvae], the phi convs under ``quant_resi`` and the buffer
    ``ema_vocab_hit_SV`` [num_scales, V] (an EMA of per-scale code hits, usage statistics only).

    Args:
        vocab_size: Codebook size V.
        z_channels: Code channels Cvae.
        patch_nums: Token-map side per scale; the last equals the latent side.
        beta: Commitment loss weight.
        quant_resi: phi residual ratio (0 replaces phi by identity).
        share_quant_resi: 0 = one phi per scale, 1 = shared, K >= 2 = K partially shared phis.

    Examples:
        >>> q = MultiScaleQuantizer(16, 4, (1, 2, 4), beta=0.25, quant_resi=0.5, share_quant_resi=2)
        >>> idx = q.f_to_indices(torch.randn(2, 4, 4, 4))
        >>> [tuple(i.shape) for i in idx]
        [(2, 1, 1), (2, 2, 2), (2, 4, 4)]
        >>> tuple(q.indices_to_teacher_input(idx).shape)  # L - 1 = 1 + 4 + 16 - 1
        (2, 20, 4)
    """

    def __init__(
        self,
        vocab_size: int,
        z_channels: int,
        patch_nums: Sequence[int],
        *,
        beta: float = 0.25,
        quant_resi: float = 0.5,
        share_quant_resi: int = 4,
    ) -> None:
        super().__init__()
        self.vocab_size = vocab_size
        self.z_channels = z_channels
        self.patch_nums = tuple(patch_nums)
        self.beta = beta
        num_scales = len(self.patch_nums)
        if num_scales < 2:
            raise ValueError(f"MultiScaleQuantizer needs at least 2 scales, got patch_nums={self.patch_nums}")
        if any(b <= a for a, b in zip(self.patch_nums, self.patch_nums[1:], strict=False)):
            raise ValueError(f"MultiScaleQuantizer patch_nums must be strictly increasing, got {self.patch_nums}")
        if not _is_int(share_quant_resi) or share_quant_resi < 0:
            raise ValueError(f"share_quant_resi must be an int >= 0, got {share_quant_resi!r}")

        def make_phi() -> nn.Module:
            return Phi(z_channels, quant_resi) if quant_resi > 1e-6 else nn.Identity()

        if share_quant_resi == 0:
            self.quant_resi = _PhiNonShared([make_phi() for _ in range(num_scales)])
        elif share_quant_resi == 1:
            self.quant_resi = _PhiShared(make_phi())
        else:
            self.quant_resi = _PhiPartiallyShared([make_phi() for _ in range(share_quant_resi)])
        # Persistent: VAR saves it, so strict loading of their checkpoint needs it.
        self.register_buffer("ema_vocab_hit_SV", torch.zeros(num_scales, vocab_size))
        self._ema_records = 0  # training bookkeeping for the EMA warm-up (VAR's record_hit)
        self.embedding = nn.Embedding(vocab_size, z_channels)

    # ---- schedule helpers ----------------------------------------------------------------------
    @property
    def num_scales(self) -> int:
        return len(self.patch_nums)

    @property
    def latent_size(self) -> int:
        return self.patch_nums[-1]

    @property
    def num_tokens(self) -> int:
        return sum(pn * pn for pn in self.patch_nums)

    def phi_index(self, si: int) -> int | None:
        """Index of the phi conv scale ``si`` uses inside ``quant_resi`` (None if shared or identity)."""
        if isinstance(self.quant_resi, _PhiShared):
            return None
        return _nearest_tick(self.quant_resi.ticks, si / (self.num_scales - 1))

    def phi(self, si: int) -> nn.Module:
        return self.quant_resi.for_ratio(si / (self.num_scales - 1))

    def split_scales(self, x_BL_: torch.Tensor, *, include_first: bool = True) -> list[torch.Tensor]:
        """Split a token-major tensor (dim 1 of size L, or L - pn0^2 with ``include_first=False``) per scale."""
        sizes = [pn * pn for pn in self.patch_nums[0 if include_first else 1:]]
        if x_BL_.dim() < 2 or x_BL_.shape[1] != sum(sizes):
            raise ValueError(f"split_scales expects dim 1 of size {sum(sizes)}, got shape {tuple(x_BL_.shape)}")
        return list(torch.split(x_BL_, sizes, dim=1))

    def _check_f(self, f_BChw: torch.Tensor) -> None:
        H = self.latent_size
        if f_BChw.dim() != 4 or f_BChw.shape[1:] != (self.z_channels, H, H):
            raise ValueError(
                f"expected a latent f_BChw of shape [B, {self.z_channels}, {H}, {H}], got {tuple(f_BChw.shape)}"
            )

    def _lift(self, h_BChw: torch.Tensor, si: int) -> torch.Tensor:
        """Bicubic-upsample a scale-si code map to the latent size (except at the last scale), then phi."""
        H = self.latent_size
        if si != self.num_scales - 1:
            h_BChw = F.interpolate(h_BChw, size=(H, H), mode="bicubic")
        return self.phi(si)(h_BChw)

    @staticmethod
    def _area(f_BChw: torch.Tensor, pn: int) -> torch.Tensor:
        return f_BChw if f_BChw.shape[-1] == pn else F.interpolate(f_BChw, size=(pn, pn), mode="area")

    def _nearest_code(self, z_NC: torch.Tensor) -> torch.Tensor:
        # Squared L2 distance ||z||^2 + ||e||^2 - 2 z.e (VAR, using_znorm=False); no gradient.
        e_VC = self.embedding.weight.detach()
        d_NV = torch.addmm(z_NC.square().sum(1, keepdim=True) + e_VC.square().sum(1), z_NC, e_VC.T,
                           beta=1.0, alpha=-2.0)
        return d_NV.argmin(dim=1)

    # ---- index <-> embedding -------------------------------------------------------------------
    def indices_to_embedding(self, idx: torch.Tensor) -> torch.Tensor:
        """Code map ``[B, pn, pn]`` (or flat ``[B, pn*pn]``) to embeddings ``h_BChw`` [B, Cvae, pn, pn]."""
        if idx.dtype not in (torch.int64, torch.int32):
            raise TypeError(f"indices must be an integer tensor, got dtype {idx.dtype}")
        if idx.dim() == 2:
            pn = int(round(idx.shape[1] ** 0.5))
            if pn * pn != idx.shape[1]:
                raise ValueError(f"flat indices [B, l] need a square l, got shape {tuple(idx.shape)}")
            idx = idx.view(idx.shape[0], pn, pn)
        if idx.dim() != 3 or idx.shape[1] != idx.shape[2]:
            raise ValueError(f"indices must be [B, pn, pn] or [B, pn*pn], got shape {tuple(idx.shape)}")
        return self.embedding(idx.long()).permute(0, 3, 1, 2)

    def probs_to_embedding(self, probs_BlV: torch.Tensor) -> torch.Tensor:
        """Expected code embedding ``probs @ codebook`` as a map ``[B, Cvae, pn, pn]`` (differentiable)."""
        if probs_BlV.dim() != 3 or probs_BlV.shape[-1] != self.vocab_size:
            raise ValueError(f"probs must be [B, pn*pn, {self.vocab_size}], got shape {tuple(probs_BlV.shape)}")
        pn = int(round(probs_BlV.shape[1] ** 0.5))
        if pn * pn != probs_BlV.shape[1]:
            raise ValueError(f"probs [B, l, V] need a square l, got shape {tuple(probs_BlV.shape)}")
        h_BlC = probs_BlV @ self.embedding.weight
        return rearrange(h_BlC, "b (h w) c -> b c h w", h=pn, w=pn)

    # ---- the shared accumulation ---------------------------------------------------------------
    def _accumulate(self, h_per_scale: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Sum lifted code maps into f_hat; after each scale but the last emit f_hat area-downsampled to the
        next scale's side (the teacher-forcing input). Not in-place, so autograd can run through it."""
        if len(h_per_scale) not in (self.num_scales - 1, self.num_scales):
            raise ValueError(f"expected {self.num_scales} (or {self.num_scales - 1}) scales, got {len(h_per_scale)}")
        B, H = h_per_scale[0].shape[0], self.latent_size
        f_hat = h_per_scale[0].new_zeros(B, self.z_channels, H, H, dtype=torch.float32)
        next_inputs: list[torch.Tensor] = []
        for si, h_BChw in enumerate(h_per_scale):
            pn = self.patch_nums[si]
            if h_BChw.shape != (B, self.z_channels, pn, pn):
                raise ValueError(
                    f"scale {si}: expected embeddings of shape [{B}, {self.z_channels}, {pn}, {pn}], "
                    f"got {tuple(h_BChw.shape)}"
                )
            f_hat = f_hat + self._lift(h_BChw.float(), si)
            if si < self.num_scales - 1:
                pn_next = self.patch_nums[si + 1]
                next_inputs.append(rearrange(self._area(f_hat, pn_next), "b c h w -> b (h w) c"))
        return torch.cat(next_inputs, dim=1), f_hat

    # ---- public conversions --------------------------------------------------------------------
    @torch.no_grad()
    def f_to_indices(self, f_BChw: torch.Tensor) -> list[torch.Tensor]:
        """Residual quantization of a latent map: one int64 ``[B, pn, pn]`` code map per scale."""
        indices, _ = self._quantize_no_grad(f_BChw)
        return indices

    @torch.no_grad()
    def residuals_per_scale(self, f_BChw: torch.Tensor) -> list[torch.Tensor]:
        """The vectors each scale matched against the codebook, ``[B*pn*pn, Cvae]`` per scale (for
        re-seeding dead codes)."""
        _, residuals = self._quantize_no_grad(f_BChw)
        return residuals

    def _quantize_no_grad(self, f_BChw: torch.Tensor, accumulate: bool = False):
        """``(indices, residuals)``; with ``accumulate`` also ``(x_BLCv_wo_first_l, f_hat_BChw)`` as
        :meth:`_accumulate` of those indices returns them: the same lifted maps summed in the same order, so the values
        are identical, without lifting every scale a second time."""
        self._check_f(f_BChw)
        f_rest = f_BChw.detach().float().clone()
        B = f_rest.shape[0]
        f_hat = torch.zeros_like(f_rest) if accumulate else None
        indices, residuals, next_inputs = [], [], []
        for si, pn in enumerate(self.patch_nums):
            rest_NC = rearrange(self._area(f_rest, pn), "b c h w -> (b h w) c")
            idx_Bhw = self._nearest_code(rest_NC).view(B, pn, pn)
            lifted = self._lift(self.indices_to_embedding(idx_Bhw).float(), si)
            f_rest = f_rest - lifted
            indices.append(idx_Bhw)
            residuals.append(rest_NC)
            if accumulate:
                f_hat = f_hat + lifted
                if si < self.num_scales - 1:
                    next_inputs.append(rearrange(self._area(f_hat, self.patch_nums[si + 1]), "b c h w -> b (h w) c"))
        if accumulate:
            return indices, residuals, torch.cat(next_inputs, dim=1), f_hat
        return indices, residuals

    def _codes_train(self) -> bool:
        return self.embedding.weight.requires_grad or any(p.requires_grad for p in self.quant_resi.parameters())

    def indices_to_fhat(self, indices: Sequence[torch.Tensor]) -> torch.Tensor:
        """All scales' code maps summed into the full-resolution ``f_hat_BChw`` (VAR ``embed_to_fhat``)."""
        if len(indices) != self.num_scales:
            raise ValueError(f"indices_to_fhat needs all {self.num_scales} scales, got {len(indices)}")
        return self._accumulate([self.indices_to_embedding(i) for i in indices])[1]

    def indices_to_teacher_input(self, indices: Sequence[torch.Tensor]) -> torch.Tensor:
        """Teacher-forcing input ``x_BLCv_wo_first_l`` [B, L - pn0^2, Cvae] (VAR ``idxBl_to_var_input``).

        Entry for scale s+1 is f_hat after scales 0..s, area-downsampled to pn_{s+1}. The last scale's
        indices are not needed (a list of num_scales - 1 maps is accepted).
        """
        h = [self.indices_to_embedding(i) for i in indices[: self.num_scales - 1]]
        if len(h) != self.num_scales - 1:
            raise ValueError(f"need at least {self.num_scales - 1} scales of indices, got {len(indices)}")
        return self._accumulate(h)[0]

    def soft_teacher_input_and_fhat(self, probs_per_scale: Sequence[torch.Tensor]) -> SoftTeacherInput:
        """Differentiable path from per-scale code probabilities to the transformer input and f_hat.

        ``probs_per_scale[s]`` is ``[B, pn_s^2, V]`` (e.g. the softmax of the transformer's logits split
        with :meth:`split_scales`). The expected embedding ``probs @ codebook`` of every scale is
        accumulated into ``f_hat`` exactly as the hard path does, so with one-hot probabilities both agree;
        gradients flow from anything computed on ``f_hat`` (the decoded map) back into the probabilities.
        """
        if len(probs_per_scale) != self.num_scales:
            raise ValueError(f"need probabilities for all {self.num_scales} scales, got {len(probs_per_scale)}")
        x, f_hat = self._accumulate([self.probs_to_embedding(p) for p in probs_per_scale])
        return SoftTeacherInput(x, f_hat)

    def soft_fhat(self, probs_BLV: torch.Tensor) -> torch.Tensor:
        """``f_hat_BChw`` of :meth:`soft_teacher_input_and_fhat` from the probabilities of all L tokens at once
        ``[B, L, V]``: one ``probs @ codebook`` product for every scale and no teacher-forcing input (what the policy's
        refinement reads), so fewer and larger calls forward and backward. Equal to float32 rounding (tested)."""
        if probs_BLV.dim() != 3 or probs_BLV.shape[1:] != (sum(p * p for p in self.patch_nums), self.vocab_size):
            raise ValueError(f"probs must be [B, {sum(p * p for p in self.patch_nums)}, {self.vocab_size}], got shape "
                             f"{tuple(probs_BLV.shape)}")
        h_BLC = (probs_BLV @ self.embedding.weight).float()
        f_hat = None
        for si, h_BlC in enumerate(self.split_scales(h_BLC)):
            pn = self.patch_nums[si]
            lifted = self._lift(rearrange(h_BlC, "b (h w) c -> b c h w", h=pn, w=pn), si)
            f_hat = lifted if f_hat is None else f_hat + lifted
        return f_hat

    def encode_teacher_input(self, f_BChw: torch.Tensor) -> TeacherInput:
        """Quantize continuous features and build the teacher-forcing input with a straight-through gradient.

        Forward values are the hard ones (:meth:`f_to_indices` then :meth:`indices_to_teacher_input`).
        Backward treats every partial reconstruction f_hat_{<=s} as the identity of ``f`` (the estimator
        VAR's quantizer uses for f_hat): the entry for scale s+1 is ``x_hard + area(f) - area(f).detach()``,
        so d(x)/d(f) is the area-downsampling operator, and ``f_hat = f_hat_hard + f - f.detach()``. Code
        embeddings and phi keep their own gradient through ``x_hard`` if they are trainable. This lets a
        map producer upstream of a frozen tokenizer encoder learn from the transformer's loss.
        """
        self._check_f(f_BChw)
        if self._codes_train():  # the codes and phi learn: x_hard and f_hat_hard carry their gradient
            indices = self.f_to_indices(f_BChw)
            x_hard, f_hat_hard = self._accumulate([self.indices_to_embedding(i) for i in indices])
        else:  # frozen (NSactor's tokenizer): one pass, the lifted maps of the quantization reused
            with torch.no_grad():
                indices, _, x_hard, f_hat_hard = self._quantize_no_grad(f_BChw, accumulate=True)
        f = f_BChw.float()
        st = [rearrange(self._area(f, pn), "b c h w -> b (h w) c") for pn in self.patch_nums[1:]]
        st_BLC = torch.cat(st, dim=1)
        x = x_hard + (st_BLC - st_BLC.detach())
        f_hat = f_hat_hard + (f - f.detach())
        return TeacherInput(indices, x, f_hat)

    def next_scale_input(
        self, si: int, f_hat_BChw: torch.Tensor, h_BChw: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One inference step (VAR ``get_next_autoregressive_input``), not in-place.

        Adds the lifted scale-``si`` code map ``h_BChw`` [B, Cvae, pn_si, pn_si] into ``f_hat`` and returns
        ``(f_hat, next_input)`` where ``next_input`` is f_hat area-downsampled to pn_{si+1}; at the last
        scale it is f_hat itself.
        """
        if not 0 <= si < self.num_scales:
            raise ValueError(f"scale index si must be in [0, {self.num_scales}), got {si}")
        f_hat_BChw = f_hat_BChw + self._lift(h_BChw.float(), si)
        if si == self.num_scales - 1:
            return f_hat_BChw, f_hat_BChw
        return f_hat_BChw, self._area(f_hat_BChw, self.patch_nums[si + 1])

    # ---- training ------------------------------------------------------------------------------
    def forward(self, f_BChw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Quantize for tokenizer training.

        Returns:
            ``(f_hat_BChw, vq_loss, hits_SV)``: the straight-through reconstruction (value f_hat, gradient
            identity to ``f``), the VQ loss ``mean_s[beta * |sg(f_hat_s) - f|^2 + |f_hat_s - sg(f)|^2]``
            (VAR: commitment + codebook, f_hat_s the cumulative reconstruction after scale s) and the
            per-scale code hit counts of this batch.
        """
        self._check_f(f_BChw)
        with torch.autocast(device_type=f_BChw.device.type, enabled=False):
            f = f_BChw.float()
            f_no_grad = f.detach()
            f_rest = f_no_grad.clone()
            f_hat = torch.zeros_like(f_no_grad)
            B = f.shape[0]
            vq_loss = f.new_zeros(())
            hits_SV = f.new_zeros(self.num_scales, self.vocab_size)
            for si, pn in enumerate(self.patch_nums):
                rest_NC = rearrange(self._area(f_rest, pn), "b c h w -> (b h w) c")
                idx_N = self._nearest_code(rest_NC)
                hits_SV[si] = idx_N.bincount(minlength=self.vocab_size).float()
                h_BChw = self._lift(self.indices_to_embedding(idx_N.view(B, pn, pn)), si)
                f_hat = f_hat + h_BChw
                f_rest = f_rest - h_BChw.detach()
                vq_loss = vq_loss + self.beta * F.mse_loss(f_hat.detach(), f) + F.mse_loss(f_hat, f_no_grad)
            vq_loss = vq_loss / self.num_scales
            f_hat_st = (f_hat.detach() - f_no_grad) + f
        if self.training:
            self._update_ema(hits_SV)
        return f_hat_st, vq_loss, hits_SV

    @torch.no_grad()
    def _update_ema(self, hits_SV: torch.Tensor) -> None:
        # VAR's warm-up: copy, then decay 0.9 for 100 records, then 0.99.
        if self._ema_records == 0:
            self.ema_vocab_hit_SV.copy_(hits_SV)
        elif self._ema_records < 100:
            self.ema_vocab_hit_SV.mul_(0.9).add_(hits_SV, alpha=0.1)
        else:
            self.ema_vocab_hit_SV.mul_(0.99).add_(hits_SV, alpha=0.01)
        self._ema_records += 1

    @torch.no_grad()
    def codebook_usage(self) -> list[float]:
        """Percent of codes whose EMA hit count reaches 8% of a uniform share, per scale.

        VAR uses the same 0.08 margin but relative to the full-resolution token count at every scale; we
        use each scale's own token count so coarse scales (a handful of tokens per batch) are not reported
        as ~0% by construction.
        """
        total_S = self.ema_vocab_hit_SV.sum(dim=1, keepdim=True)
        margin_S = 0.08 * total_S / self.vocab_size
        used = (self.ema_vocab_hit_SV >= margin_S) & (total_S > 0)
        return (used.float().mean(dim=1) * 100).tolist()

    def extra_repr(self) -> str:
        return f"patch_nums={self.patch_nums}, beta={self.beta}, V={self.vocab_size}, Cvae={self.z_channels}"


# ------------------------------------------------------------------------------------------------
# State-dict checks
# ------------------------------------------------------------------------------------------------


class CheckpointMismatchError(ValueError):
    """A state dict does not match a model key-for-key and shape-for-shape."""

    def __init__(self, missing: list[str], unexpected: list[str], mismatched: list[tuple[str, tuple, tuple]],
                 source: str = "checkpoint") -> None:
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched

        def show(items: list, limit: int = 20) -> str:
            head = ", ".join(str(i) for i in items[:limit])
            return head + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")

        parts = [f"{source} does not match the model state dict"]
        if missing:
            parts.append(f"missing keys ({len(missing)}): {show(missing)}")
        if unexpected:
            parts.append(f"unexpected keys ({len(unexpected)}): {show(unexpected)}")
        if mismatched:
            parts.append(
                f"shape mismatches ({len(mismatched)}): "
                + show([f"{k}: checkpoint {tuple(a)} vs model {tuple(b)}" for k, a, b in mismatched])
            )
        super().__init__("; ".join(parts))


def check_state_dict(model: nn.Module, state_dict: Mapping[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Raise :class:`CheckpointMismatchError` unless ``state_dict`` has exactly the model's keys and shapes."""
    if not isinstance(state_dict, Mapping):
        raise TypeError(f"{source}: expected a mapping of parameter names to tensors, got {type(state_dict).__name__}")
    bad = [k for k, v in state_dict.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise TypeError(f"{source}: non-tensor values under keys {bad[:10]}")
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    mismatched = [
        (k, tuple(state_dict[k].shape), tuple(expected[k].shape))
        for k in sorted(set(expected) & set(state_dict))
        if state_dict[k].shape != expected[k].shape
    ]
    if missing or unexpected or mismatched:
        raise CheckpointMismatchError(missing, unexpected, mismatched, source)


_NESTING_KEYS = ("state_dict", "model", "vae", "module", "vae_wo_ddp", "vae_local")


def _unwrap_state_dict(obj: object, source: str) -> Mapping[str, torch.Tensor]:
    """A raw state dict, or one nested under a common key (VAR's file is raw: train.py and the demo do
    ``vae.load_state_dict(torch.load(path), strict=True)``)."""
    if not isinstance(obj, Mapping):
        raise TypeError(f"{source}: expected a state dict (mapping), got {type(obj).__name__}")
    if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return obj
    for key in _NESTING_KEYS:
        if isinstance(obj.get(key), Mapping):
            return _unwrap_state_dict(obj[key], f"{source}[{key!r}]")
    raise TypeError(
        f"{source}: not a state dict of tensors and none of the nesting keys {_NESTING_KEYS} holds one "
        f"(top-level keys: {list(obj)[:10]})"
    )


# ------------------------------------------------------------------------------------------------
# VQVAE
# ------------------------------------------------------------------------------------------------


class MultiScaleVQVAE(nn.Module):
    """VAR's multi-scale VQVAE: encoder, quant_conv, residual quantizer, post_quant_conv, decoder.

    Maps are ``[B, in_channels, image_size, image_size]`` floats in [-1, 1]. Children are registered in
    VAR's order with VAR's names, so ``state_dict()`` keys and shapes equal VAR's ``VQVAE`` for the
    default config (see ``tests/modules/var_vqvae_manifest.json``).

    Args:
        config: Hyperparameters; defaults to :meth:`VQVAEConfig.paper`.

    Examples:
        >>> vae = MultiScaleVQVAE(VQVAEConfig.cpu()).eval()
        >>> maps = torch.rand(2, 3, 64, 64) * 2 - 1
        >>> idx = vae.encode_to_indices(maps)
        >>> [i.shape[-1] for i in idx]
        [1, 2, 3, 4, 6, 8]
        >>> tuple(vae.decode_indices(idx).shape)
        (2, 3, 64, 64)
    """

    def __init__(self, config: VQVAEConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else VQVAEConfig()
        if not isinstance(config, VQVAEConfig):
            raise TypeError(f"config must be a VQVAEConfig, got {type(config).__name__}")
        self.encoder = Encoder(config)
        self.decoder = Decoder(config)
        self.quantize = MultiScaleQuantizer(
            config.vocab_size, config.z_channels, config.patch_nums,
            beta=config.beta, quant_resi=config.quant_resi, share_quant_resi=config.share_quant_resi,
        )
        self.quant_conv = nn.Conv2d(config.z_channels, config.z_channels, kernel_size=3, padding=1)
        self.post_quant_conv = nn.Conv2d(config.z_channels, config.z_channels, kernel_size=3, padding=1)
        self.init_weights()

    @torch.no_grad()
    def init_weights(self) -> None:
        """Initialisation for training from scratch (VAR never released one; its weights are loaded).

        Every conv gets a variance-preserving ``N(0, 1/fan_in)`` and a zero bias. PyTorch's default
        (``kaiming_uniform(a=sqrt(5))``, variance ``1/(3 fan_in)``) shrinks the signal by 3x per plain conv,
        so the shortcut path through ~12 down/up-sampling convs carries almost nothing next to the
        GroupNorm-rescaled residual branches; measured on 64x64 maps with :meth:`VQVAEConfig.cpu`, the
        default init could not overfit 8 constant-colour maps in 100 Adam steps (MSE 0.068) while this
        one reached 0.007. The codebook keeps ``nn.Embedding``'s N(0, 1); pretraining re-seeds it from data.
        """
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="linear")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    # ---- encode / decode -----------------------------------------------------------------------
    def _check_images(self, images_BCHW: torch.Tensor) -> None:
        c = self.config
        if not isinstance(images_BCHW, torch.Tensor) or not images_BCHW.is_floating_point():
            raise TypeError(f"maps must be a float tensor, got {type(images_BCHW).__name__} "
                            f"{getattr(images_BCHW, 'dtype', '')}")
        if images_BCHW.dim() != 4 or images_BCHW.shape[1:] != (c.in_channels, c.image_size, c.image_size):
            raise ValueError(
                f"expected maps of shape [B, {c.in_channels}, {c.image_size}, {c.image_size}], "
                f"got {tuple(images_BCHW.shape)}"
            )

    def encode_features(self, images_BCHW: torch.Tensor) -> torch.Tensor:
        """Continuous latent ``f_BChw = quant_conv(encoder(x))`` [B, Cvae, h, w] (differentiable)."""
        self._check_images(images_BCHW)
        return self.quant_conv(self.encoder(images_BCHW))

    @torch.no_grad()
    def encode_to_indices(self, images_BCHW: torch.Tensor) -> list[torch.Tensor]:
        """Maps in [-1, 1] to one int64 ``[B, pn, pn]`` code map per scale (VAR ``img_to_idxBl``)."""
        return self.quantize.f_to_indices(self.encode_features(images_BCHW))

    def fhat_to_images(self, f_hat_BChw: torch.Tensor, *, clamp: bool = True) -> torch.Tensor:
        """Decode a quantized latent. ``clamp=True`` clamps to [-1, 1] like VAR (zero gradient outside);
        pass ``clamp=False`` when a loss on the decoded map must reach ``f_hat``."""
        out = self.decoder(self.post_quant_conv(f_hat_BChw))
        return out.clamp(-1.0, 1.0) if clamp else out

    def decode_indices(self, indices: Sequence[torch.Tensor], *, clamp: bool = True) -> torch.Tensor:
        """Per-scale code maps to maps in [-1, 1] (VAR ``idxBl_to_img`` with ``last_one=True``)."""
        return self.fhat_to_images(self.quantize.indices_to_fhat(indices), clamp=clamp)

    def forward(
        self, images_BCHW: torch.Tensor, *, return_hits: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor] | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tokenizer training pass: ``(recon, vq_loss)``, plus the per-scale hits ``[S, V]`` if asked.

        ``recon`` is unclamped so the reconstruction loss keeps its gradient everywhere.
        """
        f_hat, vq_loss, hits_SV = self.quantize(self.encode_features(images_BCHW))
        recon = self.fhat_to_images(f_hat, clamp=False)
        return (recon, vq_loss, hits_SV) if return_hits else (recon, vq_loss)

    # ---- checkpoints ---------------------------------------------------------------------------
    def load_var_state_dict(self, state_dict: Mapping[str, torch.Tensor], source: str = "state dict", *,
                            assign: bool = False) -> None:
        """Strictly load a VAR-format state dict, raising :class:`CheckpointMismatchError` on any mismatch.

        One tolerance, VAR's own (``VQVAE.load_state_dict``): ``quantize.ema_vocab_hit_SV`` may have a
        different number of scales (a tokenizer reused with another schedule); it holds usage statistics
        only, so it is reset to zeros of our shape. ``assign=True`` adopts the (float32-cast) tensors
        instead of copying, for a model built on the meta device.
        """
        state_dict = dict(state_dict)
        key, ours = "quantize.ema_vocab_hit_SV", self.quantize.ema_vocab_hit_SV
        theirs = state_dict.get(key)
        if isinstance(theirs, torch.Tensor) and theirs.dim() == 2 and theirs.shape != ours.shape \
                and theirs.shape[1] == ours.shape[1]:
            state_dict[key] = torch.zeros(ours.shape, dtype=torch.float32)
        check_state_dict(self, state_dict, source)
        if assign:
            state_dict = {k: v.float() if v.is_floating_point() else v for k, v in state_dict.items()}
        self.load_state_dict(state_dict, strict=True, assign=assign)

    @classmethod
    def from_var_checkpoint(cls, path: str, config: VQVAEConfig | None = None) -> MultiScaleVQVAE:
        """Build a model and load VAR's ``vae_ch160v4096z32.pth`` (or any VAR-format file) from a local path.

        The file is a raw state dict in VAR's release (its train.py and demo call
        ``vae.load_state_dict(torch.load(path), strict=True)``; a public load-error log of the real file
        lists ``quantize.ema_vocab_hit_SV`` and ``quantize.quant_resi.qresi_ls.{0..3}.*`` among its keys).
        One nested under ``state_dict``/``model``/``vae``/``module`` is accepted too. Loaded with
        ``weights_only=True`` on CPU; the model is built on the meta device and adopts the loaded tensors.
        """
        obj = torch.load(path, map_location="cpu", weights_only=True)
        state_dict = _unwrap_state_dict(obj, str(path))
        with torch.device("meta"):  # skip the random init of ~109M parameters that are overwritten anyway
            model = cls(config if config is not None else VQVAEConfig())
        model.load_var_state_dict(state_dict, source=str(path), assign=True)
        return model
