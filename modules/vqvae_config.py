"""Hyperparameters of the multi-scale residual VQVAE (:class:`~nsactor.modules.vqvae.MultiScaleVQVAE`).

One dataclass, validated on construction, whose fields are VAR's (FoundationVision/VAR
``models/__init__.py::build_vae_var`` and the LDM vq-f16 ``ddconfig``); the conv blocks
(:mod:`nsactor.modules.vqvae_blocks`) and the model read it. A module of its own so that the blocks can read it
without importing the model that builds them.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

__all__ = ["VQVAEConfig"]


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

