"""Pretraining of the multi-scale VQVAE on our own 2D maps.

VAR never released its tokenizer training code (FoundationVision/VAR #28, #60, #123, ...), and users
who rebuilt it report codebook collapse at the coarse scales (FoundationVision/Infinity#80). This is a
small, plain loop: MSE reconstruction plus VAR's VQ loss, AdamW, and two codebook remedies of our own:

* data-dependent initialisation: before the first step every code is seeded from encoder residuals;
* dead-code restart: every ``restart_every`` steps, codes that no scale picked in that window are
  re-seeded from the residual vectors the quantizer is matching right now, drawn scale-uniformly so
  the 1x1/2x2 scales get their share (their vectors are few and large, the fine ones many and small).

No perceptual or GAN loss (VQGAN-style): our maps are condensed feature maps, not photographs.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from nsactor.modules.vqvae import MultiScaleVQVAE, VQVAEConfig
from tqdm.auto import tqdm

__all__ = ["pretrain_vqvae", "save_vqvae_checkpoint", "load_vqvae_checkpoint"]

CHECKPOINT_FORMAT = "nsactor.vqvae/1"


def _check_maps(vqvae: MultiScaleVQVAE, maps_NCHW: torch.Tensor) -> None:
    c = vqvae.config
    if not isinstance(maps_NCHW, torch.Tensor) or not maps_NCHW.is_floating_point():
        raise TypeError(f"maps_NCHW must be a float tensor, got {type(maps_NCHW).__name__} "
                        f"{getattr(maps_NCHW, 'dtype', '')}")
    if maps_NCHW.dim() != 4 or maps_NCHW.shape[1:] != (c.in_channels, c.image_size, c.image_size):
        raise ValueError(f"maps_NCHW must be [N, {c.in_channels}, {c.image_size}, {c.image_size}], "
                         f"got {tuple(maps_NCHW.shape)}")
    lo, hi = maps_NCHW.min().item(), maps_NCHW.max().item()
    if lo < -1.0 - 1e-4 or hi > 1.0 + 1e-4:
        raise ValueError(f"maps_NCHW values must lie in [-1, 1], got range [{lo:.4g}, {hi:.4g}]")


@torch.no_grad()
def _reseed_codes(
    vqvae: MultiScaleVQVAE,
    codes_K: torch.Tensor,
    maps_BCHW: torch.Tensor,
    generator: torch.Generator,
    optimizer: torch.optim.Optimizer | None,
) -> None:
    """Overwrite codebook rows ``codes_K`` with residual vectors of ``maps_BCHW`` (scale-uniform draw)."""
    quant = vqvae.quantize
    was_training = vqvae.training
    vqvae.eval()
    residuals = quant.residuals_per_scale(vqvae.encode_features(maps_BCHW))
    vqvae.train(was_training)
    K = codes_K.numel()
    scale_K = torch.randint(len(residuals), (K,), generator=generator)
    new_KC = torch.empty(K, quant.z_channels)
    for si, res_NC in enumerate(residuals):
        sel = (scale_K == si).nonzero().flatten()
        if sel.numel():
            pick = torch.randint(res_NC.shape[0], (sel.numel(),), generator=generator)
            new_KC[sel] = res_NC[pick].cpu()
    # A little noise separates codes seeded from the same (coarse-scale) vector.
    std = new_KC.std().clamp_min(1e-6)
    new_KC += 0.01 * std * torch.randn(new_KC.shape, generator=generator)
    weight = quant.embedding.weight
    weight[codes_K] = new_KC.to(weight)
    if optimizer is not None and weight in optimizer.state:
        for value in optimizer.state[weight].values():  # stale Adam moments would drag the new rows back
            if isinstance(value, torch.Tensor) and value.shape == weight.shape:
                value[codes_K] = 0


def save_vqvae_checkpoint(vqvae: MultiScaleVQVAE, path: str | os.PathLike, *, step: int | None = None) -> None:
    """Write ``{"format", "config", "state_dict", "step"}`` atomically (tmp file + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": vqvae.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in vqvae.state_dict().items()},
        "step": step,
    }
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_vqvae_checkpoint(path: str | os.PathLike, config: VQVAEConfig) -> MultiScaleVQVAE:
    """Rebuild a VQVAE saved by :func:`save_vqvae_checkpoint` (``weights_only=True``, strict keys).

    Raises:
        ValueError: the file is not one of ours, or its stored config differs from ``config``
            (the differing fields are named), or the weights do not match
            (:class:`~nsactor.modules.vqvae.CheckpointMismatchError`).
    """
    if not isinstance(config, VQVAEConfig):
        raise TypeError(f"config must be a VQVAEConfig, got {type(config).__name__}")
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT or "state_dict" not in obj:
        raise ValueError(
            f"{path}: not an NSactor VQVAE checkpoint (expected a dict with format={CHECKPOINT_FORMAT!r} "
            f"and a state_dict; for VAR's released file use MultiScaleVQVAE.from_var_checkpoint)"
        )
    stored, wanted = obj.get("config") or {}, config.to_dict()
    differ = {k: (stored[k], v) for k, v in wanted.items() if k in stored and _as_tuple(stored[k]) != _as_tuple(v)}
    if differ:
        details = ", ".join(f"{k}: checkpoint {a!r} vs given {b!r}" for k, (a, b) in differ.items())
        raise ValueError(f"{path}: checkpoint config differs from the given config ({details})")
    model = MultiScaleVQVAE(config)
    model.load_var_state_dict(obj["state_dict"], source=str(path))
    return model


def _as_tuple(value: object) -> object:
    return tuple(value) if isinstance(value, list) else value


def pretrain_vqvae(
    vqvae: MultiScaleVQVAE,
    maps_NCHW: torch.Tensor,
    *,
    steps: int,
    batch_size: int,
    lr: float,
    seed: int,
    progress: bool = True,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int | None = None,
    weight_decay: float = 0.0,
    betas: tuple[float, float] = (0.9, 0.95),
    vq_loss_weight: float = 1.0,
    grad_clip: float | None = 1.0,
    init_codebook_from_data: bool = True,
    restart_every: int | None = 25,
) -> dict:
    """Train ``vqvae`` in place to reconstruct ``maps_NCHW``.

    Args:
        vqvae: The tokenizer; trained on its current device, left in its original train/eval mode.
        maps_NCHW: Float maps in [-1, 1] shaped ``[N, in_channels, image_size, image_size]``.
        steps: Optimiser steps.
        batch_size: Maps per step, drawn uniformly with replacement.
        lr: AdamW learning rate.
        seed: Seeds batch sampling and code re-seeding (model init is the caller's).
        progress: Show a tqdm bar.
        checkpoint_path: If given, the final weights (and every ``checkpoint_every`` steps) are written
            there atomically; reload with :func:`load_vqvae_checkpoint`.
        checkpoint_every: Period of intermediate checkpoints (None: only at the end).
        weight_decay: AdamW decoupled weight decay (0: the codebook is not pulled to zero).
        betas: AdamW betas.
        vq_loss_weight: Weight of the VQ loss next to the MSE reconstruction loss.
        grad_clip: Max global gradient norm (None: no clipping).
        init_codebook_from_data: Seed every code from encoder residuals before the first step.
        restart_every: Window (steps) for dead-code restart; None disables it.

    Returns:
        ``{"recon_loss": [float] * steps, "vq_loss": [float] * steps,
        "usage_per_scale": [[percent of codes hit in the step's batch, per scale]] * steps,
        "restarts": [(step, codes re-seeded)], "ema_usage_per_scale": [float] (quantizer EMA at the end)}``.
    """
    _check_maps(vqvae, maps_NCHW)
    for name, value in (("steps", steps), ("batch_size", batch_size)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if not lr > 0:
        raise ValueError(f"lr must be > 0, got {lr}")
    if restart_every is not None and restart_every < 1:
        raise ValueError(f"restart_every must be a positive int or None, got {restart_every}")

    device = next(vqvae.parameters()).device
    maps_NCHW = maps_NCHW.to(device)
    generator = torch.Generator().manual_seed(seed)
    params = [p for p in vqvae.parameters() if p.requires_grad]
    if not params:
        raise ValueError("vqvae has no trainable parameters (requires_grad is False everywhere)")
    optimizer = torch.optim.AdamW(params, lr=lr, betas=betas, weight_decay=weight_decay)
    quant = vqvae.quantize
    V = quant.vocab_size

    def draw(n: int) -> torch.Tensor:
        return maps_NCHW[torch.randint(maps_NCHW.shape[0], (n,), generator=generator).to(device)]

    was_training = vqvae.training
    vqvae.train()
    if init_codebook_from_data:
        _reseed_codes(vqvae, torch.arange(V), draw(max(batch_size, 16)), generator, None)

    history: dict = {"recon_loss": [], "vq_loss": [], "usage_per_scale": [], "restarts": []}
    window_hits_V = torch.zeros(V, device=device)
    bar = tqdm(range(steps), desc="vqvae pretrain", disable=not progress, leave=False)
    for step in bar:
        x = draw(batch_size)
        recon, vq_loss, hits_SV = vqvae(x, return_hits=True)
        recon_loss = F.mse_loss(recon, x)
        loss = recon_loss + vq_loss_weight * vq_loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(params, grad_clip)
        optimizer.step()

        window_hits_V += hits_SV.sum(0)
        history["recon_loss"].append(recon_loss.item())
        history["vq_loss"].append(vq_loss.item())
        history["usage_per_scale"].append(((hits_SV > 0).float().mean(1) * 100).tolist())
        if restart_every is not None and (step + 1) % restart_every == 0 and step + 1 < steps:
            dead_K = (window_hits_V == 0).nonzero().flatten().cpu()
            if dead_K.numel():
                _reseed_codes(vqvae, dead_K, x, generator, optimizer)
                history["restarts"].append((step + 1, int(dead_K.numel())))
            window_hits_V.zero_()
        if checkpoint_path is not None and checkpoint_every and (step + 1) % checkpoint_every == 0:
            save_vqvae_checkpoint(vqvae, checkpoint_path, step=step + 1)
        if progress:
            bar.set_postfix(recon=f"{history['recon_loss'][-1]:.4f}", vq=f"{history['vq_loss'][-1]:.4f}",
                            use_fine=f"{history['usage_per_scale'][-1][-1]:.0f}%")
    bar.close()
    vqvae.train(was_training)
    history["ema_usage_per_scale"] = quant.codebook_usage()
    if checkpoint_path is not None:
        save_vqvae_checkpoint(vqvae, checkpoint_path, step=steps)
    return history
