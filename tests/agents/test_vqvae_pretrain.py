"""Tests for VQVAE pretraining on small synthetic maps (cpu preset)."""

import copy

import pytest
import torch
from nsactor.agents.vqvae_pretrain import load_vqvae_checkpoint, pretrain_vqvae, save_vqvae_checkpoint
from nsactor.modules.vqvae import CheckpointMismatchError, MultiScaleVQVAE, VQVAEConfig


def rectangle_maps(n: int, size: int = 64, n_colors: int = 8, seed: int = 0) -> torch.Tensor:
    """Structured maps in [-1, 1]: a background and 1-2 axis-aligned rectangles (16-32 px), colours drawn
    from a fixed palette, like a condensed feature map's flat regions with sharp borders."""
    g = torch.Generator().manual_seed(seed)
    palette = torch.rand(n_colors, 3, generator=g) * 2 - 1
    maps = palette[torch.randint(n_colors, (n,), generator=g)][:, :, None, None].expand(n, 3, size, size).clone()
    for i in range(n):
        for _ in range(int(torch.randint(1, 3, (1,), generator=g))):
            x0, y0 = torch.randint(0, size - 16, (2,), generator=g).tolist()
            w, h = torch.randint(16, 33, (2,), generator=g).tolist()
            maps[i, :, y0:y0 + h, x0:x0 + w] = palette[int(torch.randint(n_colors, (1,), generator=g))][:, None, None]
    return maps


def _recon_mse(vqvae: MultiScaleVQVAE, maps: torch.Tensor) -> float:
    vqvae.eval()
    with torch.no_grad():
        return (vqvae.decode_indices(vqvae.encode_to_indices(maps)) - maps).square().mean().item()


def test_pretraining_reduces_token_reconstruction_error(tmp_path):
    torch.manual_seed(0)
    maps = rectangle_maps(128)
    vqvae = MultiScaleVQVAE(VQVAEConfig.cpu())
    held = maps[:32]
    before = _recon_mse(vqvae, held)
    ckpt = tmp_path / "vq" / "vqvae.pt"
    history = pretrain_vqvae(vqvae, maps, steps=90, batch_size=8, lr=2e-3, seed=0, progress=False,
                             checkpoint_path=ckpt)
    after = _recon_mse(vqvae, held)
    print(f"token reconstruction MSE: {before:.4f} -> {after:.4f} (ratio {after / before:.2f}); "
          f"data variance {maps.var().item():.4f}; restarts {history['restarts']}")
    # Measured 0.52 -> 0.15 (ratio 0.29; the variance bound 0.21) at 90 steps; the bounds leave room for float noise.
    assert after < 0.5 * before
    assert after < 0.75 * maps.var().item()  # better than predicting the dataset mean colour
    assert len(history["recon_loss"]) == len(history["vq_loss"]) == len(history["usage_per_scale"]) == 90
    assert all(len(u) == 6 for u in history["usage_per_scale"])
    assert len(history["ema_usage_per_scale"]) == 6
    # Written atomically at the end (no temporary file left) and reloadable.
    assert [p.name for p in ckpt.parent.iterdir()] == ["vqvae.pt"]
    reloaded = load_vqvae_checkpoint(ckpt, VQVAEConfig.cpu())
    assert all(torch.equal(a, b) for a, b in zip(reloaded.state_dict().values(), vqvae.state_dict().values(),
                                                  strict=True))


def test_pretraining_is_seeded_and_restarts_dead_codes():
    maps = rectangle_maps(16, seed=1)
    torch.manual_seed(0)
    base = MultiScaleVQVAE(VQVAEConfig.cpu())
    a, b = copy.deepcopy(base), copy.deepcopy(base)
    kw = dict(steps=4, batch_size=4, lr=1e-3, seed=3, progress=False, restart_every=2)
    ha, hb = pretrain_vqvae(a, maps, **kw), pretrain_vqvae(b, maps, **kw)
    assert ha["recon_loss"] == hb["recon_loss"]
    # 512 codes, at most 4 * (1+4+9+16+36+64) = 520 token slots per step: most codes die in a window.
    assert ha["restarts"] and ha["restarts"][0][0] == 2 and ha["restarts"][0][1] > 0
    assert not torch.equal(a.quantize.embedding.weight, base.quantize.embedding.weight)
    assert a.training is base.training  # mode restored


def test_pretrain_rejects_bad_input():
    vqvae = MultiScaleVQVAE(VQVAEConfig.cpu())
    good = rectangle_maps(2)
    kw = dict(steps=1, batch_size=1, lr=1e-3, seed=0, progress=False)
    with pytest.raises(ValueError, match=r"\[N, 3, 64, 64\]"):
        pretrain_vqvae(vqvae, good[:, :, :32], **kw)
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        pretrain_vqvae(vqvae, good * 3, **kw)
    with pytest.raises(TypeError, match="float"):
        pretrain_vqvae(vqvae, good.to(torch.uint8), **kw)
    with pytest.raises(ValueError, match="steps"):
        pretrain_vqvae(vqvae, good, **{**kw, "steps": 0})


def test_checkpoint_loader_errors(tmp_path):
    cfg = VQVAEConfig.cpu()
    vqvae = MultiScaleVQVAE(cfg)
    path = tmp_path / "a.pt"
    save_vqvae_checkpoint(vqvae, path, step=7)
    other = VQVAEConfig(**{**cfg.to_dict(), "vocab_size": 256})
    with pytest.raises(ValueError, match="vocab_size: checkpoint 512 vs given 256"):
        load_vqvae_checkpoint(path, other)
    raw = tmp_path / "raw.pt"
    torch.save(vqvae.state_dict(), raw)
    with pytest.raises(ValueError, match="not an NSactor VQVAE checkpoint"):
        load_vqvae_checkpoint(raw, cfg)
    broken = tmp_path / "broken.pt"
    payload = torch.load(path, weights_only=True)
    payload["state_dict"].pop("quant_conv.bias")
    torch.save(payload, broken)
    with pytest.raises(CheckpointMismatchError, match="missing keys \\(1\\): quant_conv.bias"):
        load_vqvae_checkpoint(broken, cfg)
