"""The multi-scale residual quantizer of the VQVAE (VAR ``models/quant.py``, ``VectorQuantizer2``).

It encodes one latent map ``f`` as K token maps of growing size ``pn x pn`` (``patch_nums``). At scale ``k`` the
residual ``f - f_hat`` is area-downsampled to ``pn_k``, every vector is replaced by its nearest code, the code map is
bicubic-upsampled back to the latent size, passed through a residual conv ``phi`` and added to ``f_hat``.

:class:`MultiScaleQuantizer` owns the scale schedule and every conversion between token maps and the
transformer's inputs: the hard teacher-forcing input (VAR ``idxBl_to_var_input``), the step-by-step
inference input (VAR ``get_next_autoregressive_input``), a differentiable soft path from per-scale
probabilities (how NSactor's behaviour-cloning loss reaches the transformer) and a straight-through path
from continuous features (how gradients reach a map producer upstream of a frozen tokenizer).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from einops import rearrange

from .vqvae_config import _is_int

__all__ = ["MultiScaleQuantizer", "TeacherInput", "SoftTeacherInput"]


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

