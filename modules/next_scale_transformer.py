"""VAR-style next-scale transformer conditioned on a language token.

A GPT-2 style decoder with adaptive LayerNorm (VAR, Tian et al. 2024; FoundationVision/VAR
``models/var.py``, ``models/basic_var.py``) that maps the multi-scale token pyramid of
:class:`~nsactor.modules.vqvae.MultiScaleQuantizer` to per-token logits over the codebook. Scale k's
``pn_k^2`` tokens are predicted at once from all tokens of coarser scales (block-causal attention).

NSactor's change to VAR: the class token is replaced by a language token. A linear projection of the
sentence embedding ``cond_BD`` is both the start-of-sequence token (plus ``pos_start``) and the AdaLN
condition; a learned null embedding stands in for it under condition dropout and for classifier-free
guidance, the role of VAR's extra "null class" row of ``class_emb``.

The transformer only maps tokens to logits. Every conversion between token maps and its inputs belongs to
the quantizer (``indices_to_teacher_input``, ``next_scale_input``, ...), which :meth:`generate` takes as an
argument.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import torch
import torch.nn as nn
import torch.nn.functional as F
from einops import rearrange
from timm.layers import DropPath

__all__ = [
    "NextScaleTransformerConfig",
    "NextScaleTransformer",
    "Generation",
    "ScaleQuantizer",
    "sample_top_k_top_p",
]


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass
class NextScaleTransformerConfig:
    """Hyperparameters of :class:`NextScaleTransformer`.

    Args:
        depth: Number of AdaLN self-attention blocks.
        width: Embedding width C; None gives VAR's ``depth * 64``.
        num_heads: Attention heads; None gives VAR's ``depth`` (head dim 64).
        mlp_ratio: FFN hidden width over C (VAR: 4).
        cond_dim: Size of the language embedding (384 for all-MiniLM-L6-v2, 512 for CLIP ViT-B text).
        vocab_size: Codebook size V of the tokenizer.
        z_channels: Code channels Cvae of the tokenizer.
        patch_nums: Token-map side per scale, coarse to fine (must match the tokenizer).
        cond_drop_rate: Probability of replacing the language token by the null token in training
            (VAR: 0.1), which trains the unconditional branch for classifier-free guidance.
        attn_l2_norm: L2-normalise q and k with a learned per-head scale (VAR default: True).
        shared_aln: One AdaLN projection shared by all blocks plus a per-block bias (VAR's d36 option).
        drop_path_rate: Stochastic depth at the last block, linear from 0; None gives VAR's
            ``0.1 * depth / 24``.
        dropout: Dropout after the attention projection and the FFN.
        attn_dropout: Dropout on attention weights.
        norm_eps: LayerNorm epsilon (VAR: 1e-6).
        init_std: Std of the truncated-normal init; None gives VAR's ``sqrt(1 / (3 C))``.
        init_head: Multiplier of the output head's init (VAR: 0.02).
        init_adaln: Multiplier of the AdaLN scale/shift weights' init (VAR: 0.5).
        init_adaln_gamma: Multiplier of the AdaLN gamma weights' init (VAR ``arg_util.alng`` = 1e-3, the
            value its README trains with; ``build_vae_var`` defaults to 1e-5).
    """

    depth: int = 8
    width: int | None = None
    num_heads: int | None = None
    mlp_ratio: float = 4.0
    cond_dim: int = 384
    vocab_size: int = 4096
    z_channels: int = 32
    patch_nums: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 8, 10, 13, 16)
    cond_drop_rate: float = 0.1
    attn_l2_norm: bool = True
    shared_aln: bool = False
    drop_path_rate: float | None = None
    dropout: float = 0.0
    attn_dropout: float = 0.0
    norm_eps: float = 1e-6
    init_std: float | None = None
    init_head: float = 0.02
    init_adaln: float = 0.5
    init_adaln_gamma: float = 1e-3

    def __post_init__(self) -> None:
        self.patch_nums = tuple(self.patch_nums)
        if not _is_int(self.depth) or self.depth < 1:
            raise ValueError(f"NextScaleTransformerConfig.depth must be a positive int, got {self.depth!r}")
        if self.width is None:
            self.width = self.depth * 64
        if self.num_heads is None:
            self.num_heads = self.depth
        if self.drop_path_rate is None:
            self.drop_path_rate = 0.1 * self.depth / 24
        for name in ("width", "num_heads", "cond_dim", "vocab_size", "z_channels"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"NextScaleTransformerConfig.{name} must be a positive int, got {value!r}")
        if self.width % self.num_heads:
            raise ValueError(
                f"NextScaleTransformerConfig.width={self.width} must be divisible by num_heads={self.num_heads}"
            )
        if not self.patch_nums or not all(_is_int(p) and p >= 1 for p in self.patch_nums) or any(
            b <= a for a, b in zip(self.patch_nums, self.patch_nums[1:], strict=False)
        ):
            raise ValueError(
                f"NextScaleTransformerConfig.patch_nums must be strictly increasing positive ints, "
                f"got {self.patch_nums}"
            )
        if len(self.patch_nums) < 2:
            raise ValueError(f"NextScaleTransformerConfig.patch_nums needs at least 2 scales, got {self.patch_nums}")
        for name in ("cond_drop_rate", "drop_path_rate", "dropout", "attn_dropout"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"NextScaleTransformerConfig.{name} must be in [0, 1), got {value}")
        if self.mlp_ratio <= 0:
            raise ValueError(f"NextScaleTransformerConfig.mlp_ratio must be > 0, got {self.mlp_ratio}")
        for name in ("attn_l2_norm", "shared_aln"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"NextScaleTransformerConfig.{name} must be a bool, got {getattr(self, name)!r}")

    @property
    def num_tokens(self) -> int:
        """L = sum of pn^2 over scales."""
        return sum(pn * pn for pn in self.patch_nums)

    @property
    def first_l(self) -> int:
        """Tokens of the first scale, all filled by the start token (1 for VAR's schedule)."""
        return self.patch_nums[0] ** 2

    @classmethod
    def paper(cls, cond_dim: int = 384) -> NextScaleTransformerConfig:
        """Draft paper: depth 8 (width 512, 8 heads), VAR's 10 scales and 4096-code vocabulary."""
        return cls(depth=8, cond_dim=cond_dim, vocab_size=4096, z_channels=32,
                   patch_nums=(1, 2, 3, 4, 5, 6, 8, 10, 13, 16))

    @classmethod
    def cpu(cls, cond_dim: int = 384) -> NextScaleTransformerConfig:
        """Matches :meth:`VQVAEConfig.cpu` (V 512, Cvae 16, 6 scales, L 130): depth 2, width 64, 2 heads."""
        return cls(depth=2, width=64, num_heads=2, cond_dim=cond_dim, vocab_size=512, z_channels=16,
                   patch_nums=(1, 2, 3, 4, 6, 8))


class ScaleQuantizer(Protocol):
    """What :meth:`NextScaleTransformer.generate` needs from the tokenizer's quantizer."""

    vocab_size: int
    z_channels: int
    patch_nums: tuple[int, ...]

    def indices_to_embedding(self, idx: torch.Tensor) -> torch.Tensor: ...

    def next_scale_input(
        self, si: int, f_hat_BChw: torch.Tensor, h_BChw: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]: ...


class Generation(NamedTuple):
    indices: list[torch.Tensor]  # per scale, int64 [B, pn, pn]
    f_hat_BChw: torch.Tensor  # float [B, Cvae, H, W], decode with vqvae.fhat_to_images


# ------------------------------------------------------------------------------------------------
# Blocks
# ------------------------------------------------------------------------------------------------


class _KVCache:
    """Keys and values of the scales seen so far, for one attention layer (used only by the cached paths)."""

    def __init__(self) -> None:
        self.k: torch.Tensor | None = None
        self.v: torch.Tensor | None = None

    def extend(self, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.k = k if self.k is None else torch.cat((self.k, k), dim=2)
        self.v = v if self.v is None else torch.cat((self.v, v), dim=2)
        return self.k, self.v


class SelfAttention(nn.Module):
    """Multi-head self-attention as VAR: one bias-free qkv matmul plus learned q and v biases (k has none).

    With ``attn_l2_norm`` q and k are L2-normalised and q is multiplied by a learned per-head scale
    ``exp(min(s, log 100))`` initialised at 4 (so logits stay bounded); otherwise VAR's fixed scale
    ``0.25 / sqrt(head_dim)``.
    """

    def __init__(self, width: int, num_heads: int, attn_l2_norm: bool, attn_dropout: float,
                 proj_dropout: float) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, width // num_heads
        self.attn_l2_norm = attn_l2_norm
        if attn_l2_norm:
            self.scale = 1.0
            self.scale_mul_1H11 = nn.Parameter(torch.full((1, num_heads, 1, 1), 4.0).log())
            self.max_scale_mul = math.log(100.0)
        else:
            self.scale = 0.25 / math.sqrt(self.head_dim)
        self.mat_qkv = nn.Linear(width, 3 * width, bias=False)
        self.q_bias = nn.Parameter(torch.zeros(width))
        self.v_bias = nn.Parameter(torch.zeros(width))
        self.proj = nn.Linear(width, width)
        self.proj_drop = nn.Dropout(proj_dropout) if proj_dropout > 0 else nn.Identity()
        self.attn_dropout = attn_dropout

    def forward(self, x_BLC: torch.Tensor, attn_mask_LL: torch.Tensor | None = None,
                cache: _KVCache | None = None) -> torch.Tensor:
        bias = torch.cat((self.q_bias, torch.zeros_like(self.q_bias), self.v_bias))
        qkv = F.linear(x_BLC, self.mat_qkv.weight, bias)
        q, k, v = rearrange(qkv, "b l (three h c) -> three b h l c", three=3, h=self.num_heads)
        if self.attn_l2_norm:
            scale_mul = self.scale_mul_1H11.clamp_max(self.max_scale_mul).exp()
            q = F.normalize(q, dim=-1) * scale_mul
            k = F.normalize(k, dim=-1)
        if cache is not None:
            k, v = cache.extend(k, v)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask_LL, dropout_p=self.attn_dropout if self.training else 0.0,
            scale=self.scale,
        )
        return self.proj_drop(self.proj(rearrange(out, "b h l c -> b l (h c)")))


class FFN(nn.Module):
    def __init__(self, width: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.fc1 = nn.Linear(width, hidden)
        self.act = nn.GELU(approximate="tanh")  # VAR
        self.fc2 = nn.Linear(hidden, width)
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x_BLC: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.act(self.fc1(x_BLC))))


class AdaLNSelfAttn(nn.Module):
    """Pre-norm transformer block whose LayerNorms (no affine) are modulated by the condition.

    ``SiLU -> Linear(C, 6C)`` of the condition gives ``gamma1, gamma2, scale1, scale2, shift1, shift2``:
    ``x += gamma1 * attn(LN(x) * (1 + scale1) + shift1)`` and the same with the FFN and the ``2`` set.
    With ``shared_aln`` the model computes the 6C projection once and each block adds its own bias
    ``ada_gss``.
    """

    def __init__(self, config: NextScaleTransformerConfig, drop_path: float) -> None:
        super().__init__()
        C = config.width
        self.C = C
        self.attn = SelfAttention(C, config.num_heads, config.attn_l2_norm, config.attn_dropout, config.dropout)
        self.ffn = FFN(C, round(C * config.mlp_ratio), config.dropout)
        self.ln_wo_grad = nn.LayerNorm(C, eps=config.norm_eps, elementwise_affine=False)
        self.drop_path = DropPath(drop_path) if drop_path > 0 else nn.Identity()
        self.shared_aln = config.shared_aln
        if self.shared_aln:
            self.ada_gss = nn.Parameter(torch.randn(1, 1, 6, C) / C**0.5)
        else:
            self.ada_lin = nn.Sequential(nn.SiLU(), nn.Linear(C, 6 * C))

    def forward(self, x_BLC: torch.Tensor, cond_BC_or_gss: torch.Tensor, attn_mask_LL: torch.Tensor | None,
                cache: _KVCache | None = None) -> torch.Tensor:
        if self.shared_aln:
            gss_B16C = self.ada_gss + cond_BC_or_gss
        else:
            gss_B16C = self.ada_lin(cond_BC_or_gss).view(-1, 1, 6, self.C)
        gamma1, gamma2, scale1, scale2, shift1, shift2 = gss_B16C.unbind(2)
        h = self.ln_wo_grad(x_BLC) * (1 + scale1) + shift1
        x_BLC = x_BLC + self.drop_path(self.attn(h, attn_mask_LL, cache) * gamma1)
        h = self.ln_wo_grad(x_BLC) * (1 + scale2) + shift2
        return x_BLC + self.drop_path(self.ffn(h) * gamma2)


class AdaLNBeforeHead(nn.Module):
    """Final condition-modulated LayerNorm (scale and shift) before the vocabulary head."""

    def __init__(self, width: int, eps: float) -> None:
        super().__init__()
        self.C = width
        self.ln_wo_grad = nn.LayerNorm(width, eps=eps, elementwise_affine=False)
        self.ada_lin = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))

    def forward(self, x_BLC: torch.Tensor, cond_BC: torch.Tensor) -> torch.Tensor:
        scale, shift = self.ada_lin(cond_BC).view(-1, 1, 2, self.C).unbind(2)
        return self.ln_wo_grad(x_BLC) * (1 + scale) + shift


# ------------------------------------------------------------------------------------------------
# Sampling
# ------------------------------------------------------------------------------------------------


def sample_top_k_top_p(logits_BlV: torch.Tensor, top_k: int = 0, top_p: float = 0.0,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """Sample one index per token from softmax(logits) after top-k and nucleus filtering (VAR semantics:
    ``top_k <= 0`` and ``top_p <= 0`` disable the filters). Returns int64 ``[B, l]``."""
    B, n_tok, V = logits_BlV.shape
    logits = logits_BlV.float().clone()
    if top_k > 0:
        kth = logits.topk(min(top_k, V), dim=-1).values[..., -1:]
        logits = logits.masked_fill(logits < kth, -torch.inf)
    if top_p > 0:
        sorted_logits, sorted_idx = logits.sort(dim=-1, descending=False)
        remove = sorted_logits.softmax(dim=-1).cumsum(dim=-1) <= (1 - top_p)
        remove[..., -1:] = False  # always keep the most likely token
        logits = logits.masked_fill(remove.scatter(-1, sorted_idx, remove), -torch.inf)
    probs = logits.softmax(dim=-1).view(-1, V)
    return torch.multinomial(probs, num_samples=1, generator=generator).view(B, n_tok)


# ------------------------------------------------------------------------------------------------
# Model
# ------------------------------------------------------------------------------------------------


class NextScaleTransformer(nn.Module):
    """Language-conditioned next-scale prediction transformer (VAR with the class token replaced).

    Args:
        config: Hyperparameters (see :class:`NextScaleTransformerConfig`).

    Examples:
        >>> cfg = NextScaleTransformerConfig.cpu()
        >>> model = NextScaleTransformer(cfg).eval()
        >>> x = torch.randn(2, cfg.num_tokens - cfg.first_l, cfg.z_channels)
        >>> tuple(model(torch.randn(2, cfg.cond_dim), x).shape)
        (2, 130, 512)
    """

    def __init__(self, config: NextScaleTransformerConfig) -> None:
        super().__init__()
        if not isinstance(config, NextScaleTransformerConfig):
            raise TypeError(f"config must be a NextScaleTransformerConfig, got {type(config).__name__}")
        self.config = c = config
        C, L = c.width, c.num_tokens
        self.begin_ends: list[tuple[int, int]] = []
        cur = 0
        for pn in c.patch_nums:
            self.begin_ends.append((cur, cur + pn * pn))
            cur += pn * pn

        # 1. inputs: code embedding and the language token (replaces VAR's class_emb)
        self.word_embed = nn.Linear(c.z_channels, C)
        self.cond_proj = nn.Linear(c.cond_dim, C)
        self.null_cond = nn.Parameter(torch.zeros(1, C))  # condition-dropped / CFG-unconditional token
        self.pos_start = nn.Parameter(torch.zeros(1, c.first_l, C))
        # 2. absolute position per token and a per-scale level embedding
        self.pos_1LC = nn.Parameter(torch.zeros(1, L, C))
        self.lvl_embed = nn.Embedding(len(c.patch_nums), C)
        # 3. blocks
        self.shared_ada_lin = nn.Sequential(nn.SiLU(), nn.Linear(C, 6 * C)) if c.shared_aln else None
        dpr = [c.drop_path_rate * i / max(c.depth - 1, 1) for i in range(c.depth)]  # linear, as VAR
        self.blocks = nn.ModuleList(AdaLNSelfAttn(c, dpr[i]) for i in range(c.depth))
        # 4. head
        self.head_nm = AdaLNBeforeHead(C, c.norm_eps)
        self.head = nn.Linear(C, c.vocab_size)

        # Block-causal mask for teacher forcing: token of scale i sees scale j iff j <= i (True = attend).
        # Derived buffers, not saved.
        lvl_L = torch.cat([torch.full((pn * pn,), i) for i, pn in enumerate(c.patch_nums)])
        self.register_buffer("lvl_1L", lvl_L.view(1, L), persistent=False)
        self.register_buffer("attn_mask_LL", lvl_L[:, None] >= lvl_L[None, :], persistent=False)
        self.init_weights()

    # ---- init ----------------------------------------------------------------------------------
    @torch.no_grad()
    def init_weights(self) -> None:
        """VAR ``init_weights``: truncated-normal ``std = sqrt(1/(3C))`` for every Linear/Embedding and the
        position parameters, zero biases; the vocabulary head scaled by ``init_head`` (0.02) so initial
        logits are near uniform; AdaLN scale/shift weights by ``init_adaln`` (0.5) and gamma weights by
        ``init_adaln_gamma`` so each block starts close to identity; ``attn.proj`` and ``ffn.fc2`` divided by
        ``sqrt(2 depth)`` (GPT-2 residual scaling)."""
        c = self.config
        std = c.init_std if c.init_std is not None else math.sqrt(1 / c.width / 3)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=std)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Embedding):
                nn.init.trunc_normal_(m.weight, std=std)
        for p in (self.null_cond, self.pos_start, self.pos_1LC):
            nn.init.trunc_normal_(p, std=std)
        self.head.weight.mul_(c.init_head)
        self.head_nm.ada_lin[-1].weight.mul_(c.init_adaln)
        C = c.width
        for block in self.blocks:
            block.attn.proj.weight.div_(math.sqrt(2 * c.depth))
            block.ffn.fc2.weight.div_(math.sqrt(2 * c.depth))
            if block.shared_aln:
                block.ada_gss[:, :, 2:].mul_(c.init_adaln)
                block.ada_gss[:, :, :2].mul_(c.init_adaln_gamma)
            else:
                w = block.ada_lin[-1].weight  # rows [gamma1, gamma2 | scale1, scale2, shift1, shift2]
                w[2 * C:].mul_(c.init_adaln)
                w[: 2 * C].mul_(c.init_adaln_gamma)

    # ---- condition -----------------------------------------------------------------------------
    def embed_condition(self, cond_BD: torch.Tensor, drop_cond_B: torch.Tensor | None = None) -> torch.Tensor:
        """Language token ``[B, C]``: ``cond_proj(cond_BD)``, replaced by the null token where dropped.

        ``drop_cond_B`` (bool ``[B]``) forces which rows are dropped; if None, rows are dropped at random
        with ``cond_drop_rate`` in training mode and never in eval mode.
        """
        c = self.config
        if not isinstance(cond_BD, torch.Tensor) or not cond_BD.is_floating_point():
            raise TypeError(f"cond_BD must be a float tensor, got {type(cond_BD).__name__} "
                            f"{getattr(cond_BD, 'dtype', '')}")
        if cond_BD.dim() != 2 or cond_BD.shape[1] != c.cond_dim:
            raise ValueError(f"cond_BD must be [B, {c.cond_dim}], got {tuple(cond_BD.shape)}")
        B = cond_BD.shape[0]
        tok_BC = self.cond_proj(cond_BD)
        if drop_cond_B is None and self.training and c.cond_drop_rate > 0:
            drop_cond_B = torch.rand(B, device=cond_BD.device) < c.cond_drop_rate
        if drop_cond_B is not None:
            if drop_cond_B.dtype != torch.bool or drop_cond_B.shape != (B,):
                raise ValueError(f"drop_cond_B must be a bool tensor of shape [{B}], got "
                                 f"{drop_cond_B.dtype} {tuple(drop_cond_B.shape)}")
            tok_BC = torch.where(drop_cond_B[:, None], self.null_cond.to(tok_BC.dtype), tok_BC)
        return tok_BC

    def _adaln_input(self, cond_BC: torch.Tensor) -> torch.Tensor:
        if self.shared_ada_lin is None:
            return cond_BC
        return self.shared_ada_lin(cond_BC).view(-1, 1, 6, self.config.width)

    def _logits(self, x_BLC: torch.Tensor, cond_BC: torch.Tensor) -> torch.Tensor:
        return self.head(self.head_nm(x_BLC, cond_BC))

    # ---- teacher forcing -----------------------------------------------------------------------
    def forward(self, cond_BD: torch.Tensor, x_BLCv_wo_first_l: torch.Tensor, *,
                drop_cond_B: torch.Tensor | None = None) -> torch.Tensor:
        """Teacher-forced logits ``[B, L, V]`` under the block-causal mask.

        Args:
            cond_BD: Language embedding ``[B, cond_dim]``.
            x_BLCv_wo_first_l: Quantizer teacher input ``[B, L - first_l, z_channels]``
                (``quantize.indices_to_teacher_input`` or one of its soft/straight-through variants).
            drop_cond_B: Optional bool ``[B]`` forcing condition dropout per row.
        """
        c = self.config
        L = c.num_tokens
        if x_BLCv_wo_first_l.dim() != 3 or x_BLCv_wo_first_l.shape[1:] != (L - c.first_l, c.z_channels):
            raise ValueError(f"x_BLCv_wo_first_l must be [B, {L - c.first_l}, {c.z_channels}], "
                             f"got {tuple(x_BLCv_wo_first_l.shape)}")
        B = cond_BD.shape[0]
        if x_BLCv_wo_first_l.shape[0] != B:
            raise ValueError(f"batch mismatch: cond_BD has {B} rows, x_BLCv_wo_first_l {x_BLCv_wo_first_l.shape[0]}")
        cond_BC = self.embed_condition(cond_BD, drop_cond_B)
        sos_BlC = cond_BC[:, None, :].expand(B, c.first_l, -1) + self.pos_start
        x_BLC = torch.cat((sos_BlC, self.word_embed(x_BLCv_wo_first_l.float())), dim=1)
        x_BLC = x_BLC + self.lvl_embed(self.lvl_1L) + self.pos_1LC
        ada = self._adaln_input(cond_BC)
        for block in self.blocks:
            x_BLC = block(x_BLC, ada, self.attn_mask_LL)
        return self._logits(x_BLC, cond_BC)

    # ---- scale by scale with a KV cache ---------------------------------------------------------
    def _first_tokens(self, cond_BC: torch.Tensor, lvl_pos_1LC: torch.Tensor) -> torch.Tensor:
        c = self.config
        return (cond_BC[:, None, :].expand(-1, c.first_l, -1) + self.pos_start
                + lvl_pos_1LC[:, : c.first_l])

    def _step(self, tokens_BlC: torch.Tensor, cond_BC: torch.Tensor, ada: torch.Tensor,
              caches: list[_KVCache]) -> torch.Tensor:
        x = tokens_BlC
        for block, cache in zip(self.blocks, caches, strict=True):
            x = block(x, ada, None, cache)  # no mask: the cache holds only coarser scales
        return self._logits(x, cond_BC)

    def forward_cached(self, cond_BD: torch.Tensor, inputs_per_scale: Sequence[torch.Tensor], *,
                       drop_cond_B: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Scale-by-scale logits with a KV cache and no mask; equals :meth:`forward` split per scale.

        Args:
            cond_BD: Language embedding ``[B, cond_dim]``.
            inputs_per_scale: Teacher inputs of scales 1.. (``[B, pn_s^2, z_channels]`` each, e.g.
                ``quantize.split_scales(x_BLCv_wo_first_l, include_first=False)``); k of them give the
                logits of scales 0..k.
            drop_cond_B: As in :meth:`forward`.

        Returns:
            ``len(inputs_per_scale) + 1`` tensors ``[B, pn_s^2, V]``.
        """
        c = self.config
        if len(inputs_per_scale) > len(c.patch_nums) - 1:
            raise ValueError(f"at most {len(c.patch_nums) - 1} scales of inputs, got {len(inputs_per_scale)}")
        cond_BC = self.embed_condition(cond_BD, drop_cond_B)
        ada = self._adaln_input(cond_BC)
        lvl_pos_1LC = self.lvl_embed(self.lvl_1L) + self.pos_1LC
        caches = [_KVCache() for _ in self.blocks]
        logits = [self._step(self._first_tokens(cond_BC, lvl_pos_1LC), cond_BC, ada, caches)]
        for si, x_BlCv in enumerate(inputs_per_scale, start=1):
            pn = c.patch_nums[si]
            if x_BlCv.shape != (cond_BD.shape[0], pn * pn, c.z_channels):
                raise ValueError(f"inputs_per_scale[{si - 1}] (scale {si}) must be "
                                 f"[{cond_BD.shape[0]}, {pn * pn}, {c.z_channels}], got {tuple(x_BlCv.shape)}")
            bg, ed = self.begin_ends[si]
            tokens = self.word_embed(x_BlCv.float()) + lvl_pos_1LC[:, bg:ed]
            logits.append(self._step(tokens, cond_BC, ada, caches))
        return logits

    # ---- sampling ------------------------------------------------------------------------------
    @torch.no_grad()
    def generate(self, cond_BD: torch.Tensor, quantizer: ScaleQuantizer, *, cfg: float = 1.5, top_k: int = 0,
                 top_p: float = 0.0, generator: torch.Generator | None = None) -> Generation:
        """Sample a token pyramid scale by scale (VAR ``autoregressive_infer_cfg``).

        Classifier-free guidance runs the batch twice (language token, null token) and mixes the logits
        as ``(1 + t) l_cond - t l_null`` with ``t = cfg * si / (num_scales - 1)``, VAR's linear ramp
        (no guidance at the 1x1 scale, full ``cfg`` at the last). ``cfg=0`` skips the null branch.
        Call in eval mode (dropout and drop path are not switched off here).

        Returns:
            :class:`Generation` with the sampled indices per scale and ``f_hat_BChw``.
        """
        c = self.config
        if (quantizer.vocab_size, quantizer.z_channels, tuple(quantizer.patch_nums)) != (
            c.vocab_size, c.z_channels, c.patch_nums
        ):
            raise ValueError(
                f"quantizer (V={quantizer.vocab_size}, Cvae={quantizer.z_channels}, "
                f"patch_nums={tuple(quantizer.patch_nums)}) does not match the transformer "
                f"(V={c.vocab_size}, Cvae={c.z_channels}, patch_nums={c.patch_nums})"
            )
        if cfg < 0:
            raise ValueError(f"cfg must be >= 0, got {cfg}")
        B = cond_BD.shape[0]
        guided = cfg > 0
        cond_BC = self.embed_condition(cond_BD, torch.zeros(B, dtype=torch.bool, device=cond_BD.device))
        if guided:
            cond_BC = torch.cat((cond_BC, self.null_cond.expand(B, -1).to(cond_BC.dtype)), dim=0)
        ada = self._adaln_input(cond_BC)
        lvl_pos_1LC = self.lvl_embed(self.lvl_1L) + self.pos_1LC
        caches = [_KVCache() for _ in self.blocks]
        tokens = self._first_tokens(cond_BC, lvl_pos_1LC)
        H = c.patch_nums[-1]
        f_hat = cond_BD.new_zeros(B, c.z_channels, H, H, dtype=torch.float32)
        indices: list[torch.Tensor] = []
        last = len(c.patch_nums) - 1
        for si, pn in enumerate(c.patch_nums):
            logits_BlV = self._step(tokens, cond_BC, ada, caches).float()
            if guided:
                t = cfg * si / last
                logits_BlV = (1 + t) * logits_BlV[:B] - t * logits_BlV[B:]
            idx_Bl = sample_top_k_top_p(logits_BlV, top_k=top_k, top_p=top_p, generator=generator)
            idx_Bhw = idx_Bl.view(B, pn, pn)
            indices.append(idx_Bhw)
            f_hat, next_BChw = quantizer.next_scale_input(si, f_hat, quantizer.indices_to_embedding(idx_Bhw))
            if si != last:
                bg, ed = self.begin_ends[si + 1]
                tokens = self.word_embed(rearrange(next_BChw, "b c h w -> b (h w) c")) + lvl_pos_1LC[:, bg:ed]
                if guided:
                    tokens = tokens.repeat(2, 1, 1)
        return Generation(indices, f_hat)
