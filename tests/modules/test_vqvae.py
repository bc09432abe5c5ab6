"""Tests for the multi-scale VQVAE and its quantizer.

``var_vqvae_manifest.json`` (next to this file) is ``{state-dict key: shape}`` of VAR's ``VQVAE`` built
with ``build_vae_var``'s tokenizer arguments (V=4096, Cvae=32, ch=160, share_quant_resi=4, the 10-scale
``patch_nums``; ``ch_mult=(1,1,2,2,4)``, ``num_res_blocks=2``, ``using_sa``/``using_mid_sa`` hard-coded in
VAR's ``models/vqvae.py``). It was derived without instantiating any module, by walking VAR's constructors
by hand, as :func:`_var_vqvae_manifest` below does (FoundationVision/VAR ``models/basic_vae.py``
``Encoder``/``Decoder``/``ResnetBlock``/``AttnBlock``/``Downsample2x``/``Upsample2x``, ``models/quant.py``
``VectorQuantizer2``/``PhiPartiallyShared``/``Phi``, ``models/vqvae.py`` ``VQVAE``): 324 entries, 108,948,355
parameters plus the ``quantize.ema_vocab_hit_SV`` buffer. A public error log of someone loading the real
file into a modified model lists ``quantize.ema_vocab_hit_SV`` and ``quantize.quant_resi.qresi_ls.{0..3}.*``
among the file's keys, which agrees. ``test_manifest_matches_the_derivation`` keeps the JSON and the
derivation in sync.
"""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from nsactor.modules.vqvae import (
    CheckpointMismatchError,
    MultiScaleQuantizer,
    MultiScaleVQVAE,
    VQVAEConfig,
)

MANIFEST_PATH = Path(__file__).with_name("var_vqvae_manifest.json")


def _var_vqvae_manifest(V=4096, Cvae=32, ch=160, ch_mult=(1, 1, 2, 2, 4), num_res_blocks=2, in_channels=3,
                        using_sa=True, using_mid_sa=True, share_quant_resi=4,
                        patch_nums=(1, 2, 3, 4, 5, 6, 8, 10, 13, 16)) -> dict[str, list[int]]:
    """VAR's VQVAE state-dict shapes, from its constructors' loops (our reading; see module docstring)."""
    d: dict[str, list[int]] = {}

    def conv(name, cin, cout, k):
        d[f"{name}.weight"], d[f"{name}.bias"] = [cout, cin, k, k], [cout]

    def norm(name, c):
        d[f"{name}.weight"], d[f"{name}.bias"] = [c], [c]

    def resnet(name, cin, cout):
        norm(f"{name}.norm1", cin)
        conv(f"{name}.conv1", cin, cout, 3)
        norm(f"{name}.norm2", cout)
        conv(f"{name}.conv2", cout, cout, 3)
        if cin != cout:
            conv(f"{name}.nin_shortcut", cin, cout, 1)

    def attn(name, c):
        norm(f"{name}.norm", c)
        conv(f"{name}.qkv", c, 3 * c, 1)
        conv(f"{name}.proj_out", c, c, 1)

    n = len(ch_mult)
    conv("encoder.conv_in", in_channels, ch, 3)
    in_mult = (1, *ch_mult)
    for i in range(n):
        block_in, block_out = ch * in_mult[i], ch * ch_mult[i]
        for j in range(num_res_blocks):
            resnet(f"encoder.down.{i}.block.{j}", block_in, block_out)
            block_in = block_out
            if i == n - 1 and using_sa:
                attn(f"encoder.down.{i}.attn.{j}", block_in)
        if i != n - 1:
            conv(f"encoder.down.{i}.downsample.conv", block_in, block_in, 3)
    resnet("encoder.mid.block_1", block_in, block_in)
    if using_mid_sa:
        attn("encoder.mid.attn_1", block_in)
    resnet("encoder.mid.block_2", block_in, block_in)
    norm("encoder.norm_out", block_in)
    conv("encoder.conv_out", block_in, Cvae, 3)

    block_in = ch * ch_mult[-1]
    conv("decoder.conv_in", Cvae, block_in, 3)
    resnet("decoder.mid.block_1", block_in, block_in)
    if using_mid_sa:
        attn("decoder.mid.attn_1", block_in)
    resnet("decoder.mid.block_2", block_in, block_in)
    for i in reversed(range(n)):
        block_out = ch * ch_mult[i]
        for j in range(num_res_blocks + 1):
            resnet(f"decoder.up.{i}.block.{j}", block_in, block_out)
            block_in = block_out
            if i == n - 1 and using_sa:
                attn(f"decoder.up.{i}.attn.{j}", block_in)
        if i != 0:
            conv(f"decoder.up.{i}.upsample.conv", block_in, block_in, 3)
    norm("decoder.norm_out", block_in)
    conv("decoder.conv_out", block_in, in_channels, 3)

    for k in range(share_quant_resi):
        conv(f"quantize.quant_resi.qresi_ls.{k}", Cvae, Cvae, 3)
    d["quantize.ema_vocab_hit_SV"] = [len(patch_nums), V]
    d["quantize.embedding.weight"] = [V, Cvae]
    conv("quant_conv", Cvae, Cvae, 3)  # quant_conv_ks = 3
    conv("post_quant_conv", Cvae, Cvae, 3)
    return d


@pytest.fixture(scope="module")
def manifest() -> dict[str, list[int]]:
    return json.loads(MANIFEST_PATH.read_text())


@pytest.fixture(scope="module")
def paper_vqvae() -> MultiScaleVQVAE:
    with torch.device("meta"):  # shapes only: building 109M real parameters takes seconds
        return MultiScaleVQVAE(VQVAEConfig.paper())


@pytest.fixture(scope="module")
def cpu_vqvae() -> MultiScaleVQVAE:
    torch.manual_seed(0)
    return MultiScaleVQVAE(VQVAEConfig.cpu()).eval()


def _maps(B=2, size=64, seed=0):
    return torch.rand(B, 3, size, size, generator=torch.Generator().manual_seed(seed)) * 2 - 1


# ---- config ------------------------------------------------------------------------------------


def test_defaults_are_var_preset():
    c = VQVAEConfig()
    assert (c.vocab_size, c.z_channels, c.ch, c.ch_mult, c.share_quant_resi) == (4096, 32, 160, (1, 1, 2, 2, 4), 4)
    assert c.downsample == 16 and c.latent_size == 16 and c.num_tokens == 680
    cpu = VQVAEConfig.cpu()
    assert cpu.downsample == 8 and cpu.latent_size == 8 and cpu.num_tokens == 130


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"patch_nums": (1, 2, 4, 8)}, r"patch_nums\[-1\]=8 must equal the latent size"),
        ({"image_size": 250}, "divisible by the encoder downsample"),
        ({"patch_nums": (1, 3, 2, 16)}, "strictly increasing"),
        ({"patch_nums": (16,)}, "at least 2"),
        ({"ch": 48}, "divisible by norm_groups"),
        ({"vocab_size": 0}, "vocab_size"),
        ({"quant_resi": 1.5}, "quant_resi"),
        ({"share_quant_resi": -1}, "share_quant_resi"),
    ],
)
def test_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VQVAEConfig(**kwargs)


def test_config_accepts_lists_from_yaml():
    c = VQVAEConfig(ch_mult=[1, 1, 2, 2, 4], patch_nums=list(range(1, 17)))
    assert isinstance(c.ch_mult, tuple) and isinstance(c.patch_nums, tuple)


# ---- VAR checkpoint compatibility ----------------------------------------------------------------


def test_manifest_matches_the_derivation(manifest):
    assert manifest == _var_vqvae_manifest()
    n_params = sum(math.prod(s) for k, s in manifest.items() if k != "quantize.ema_vocab_hit_SV")
    assert (len(manifest), n_params) == (324, 108_948_355)


def test_default_state_dict_equals_var_manifest(paper_vqvae, manifest):
    ours = {k: list(v.shape) for k, v in paper_vqvae.state_dict().items()}
    assert set(ours) - set(manifest) == set(), "keys VAR does not have"
    assert set(manifest) - set(ours) == set(), "VAR keys we lack"
    assert ours == manifest
    n_params = sum(p.numel() for p in paper_vqvae.parameters())
    print(f"MultiScaleVQVAE paper preset: {n_params:,} parameters")
    assert n_params == 108_948_355


def test_from_var_checkpoint_loads_synthetic_file_strictly(tmp_path, manifest):
    g = torch.Generator().manual_seed(0)
    state = {k: torch.randn(s, generator=g) for k, s in manifest.items()}
    path = tmp_path / "vae_ch160v4096z32.pth"
    torch.save(state, path)
    model = MultiScaleVQVAE.from_var_checkpoint(str(path))
    loaded = model.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in state.items())
    assert all(p.device.type == "cpu" and p.dtype == torch.float32 for p in model.state_dict().values())
    # The loaded model runs: quantize a random latent with VAR's 10 scales.
    idx = model.quantize.f_to_indices(torch.randn(1, 32, 16, 16))
    assert [i.shape[-1] for i in idx] == [1, 2, 3, 4, 5, 6, 8, 10, 13, 16]


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda sd: sd.pop("decoder.conv_out.bias"), "missing keys (1): decoder.conv_out.bias"),
        (lambda sd: sd.__setitem__("quantize.extra", torch.zeros(1)), "unexpected keys (1): quantize.extra"),
        (lambda sd: sd.__setitem__("quantize.embedding.weight", torch.zeros(4096, 16)),
         "quantize.embedding.weight: checkpoint (4096, 16) vs model (4096, 32)"),
    ],
)
def test_var_state_dict_mismatch_gives_clear_error(paper_vqvae, edit, fragment):
    sd = {k: v.clone() for k, v in paper_vqvae.state_dict().items()}
    edit(sd)
    with pytest.raises(CheckpointMismatchError) as info:
        paper_vqvae.load_var_state_dict(sd)
    assert fragment in str(info.value)


def test_ema_buffer_with_other_scale_count_is_tolerated_like_var(cpu_vqvae):
    sd = {k: v.clone() for k, v in cpu_vqvae.state_dict().items()}
    sd["quantize.ema_vocab_hit_SV"] = torch.ones(10, cpu_vqvae.config.vocab_size)
    cpu_vqvae.load_var_state_dict(sd)
    assert cpu_vqvae.quantize.ema_vocab_hit_SV.shape == (6, 512)


def test_from_var_checkpoint_file_errors_and_nesting(tmp_path, cpu_vqvae):
    cfg = cpu_vqvae.config
    sd = cpu_vqvae.state_dict()
    nested = tmp_path / "nested.pth"
    torch.save({"state_dict": sd, "epoch": 3}, nested)
    model = MultiScaleVQVAE.from_var_checkpoint(str(nested), cfg)
    assert torch.equal(model.quantize.embedding.weight, cpu_vqvae.quantize.embedding.weight)
    bad = tmp_path / "bad.pth"
    torch.save({k: v for k, v in sd.items() if not k.startswith("decoder.up.0.")} | {"foo": torch.zeros(2)}, bad)
    pattern = r"bad\.pth.*missing keys .*decoder\.up\.0\..*unexpected keys \(1\): foo"
    with pytest.raises(CheckpointMismatchError, match=pattern):
        MultiScaleVQVAE.from_var_checkpoint(str(bad), cfg)
    junk = tmp_path / "junk.pth"
    torch.save({"meta": {"step": 1}}, junk)
    with pytest.raises(TypeError, match="not a state dict"):
        MultiScaleVQVAE.from_var_checkpoint(str(junk), cfg)


# ---- quantizer ---------------------------------------------------------------------------------


def test_phi_selection_matches_var_ticks(paper_vqvae):
    q = paper_vqvae.quantize
    # VAR: PhiPartiallyShared ticks = np.linspace(1/3/K, 1-1/3/K, K) for K == 4, argmin |ticks - si/(SN-1)|.
    # si = 2 and 7 are exact midpoints (2/9, 7/9); numpy's rounding sends them to phi 1 and 3.
    ticks = np.linspace(1 / 3 / 4, 1 - 1 / 3 / 4, 4)
    var_choice = [int(np.argmin(np.abs(ticks - si / 9))) for si in range(10)]
    assert var_choice == [0, 0, 1, 1, 1, 2, 2, 3, 3, 3]
    assert [q.phi_index(si) for si in range(10)] == var_choice
    assert q.phi(2) is q.quant_resi.qresi_ls[1]


def test_shared_and_per_scale_phi_keys():
    shared = MultiScaleQuantizer(8, 4, (1, 2, 4), share_quant_resi=1)
    per_scale = MultiScaleQuantizer(8, 4, (1, 2, 4), share_quant_resi=0)
    assert "quant_resi.qresi.weight" in shared.state_dict()
    assert {"quant_resi.0.weight", "quant_resi.2.weight"} <= set(per_scale.state_dict())
    assert [per_scale.phi_index(si) for si in range(3)] == [0, 1, 2]


@pytest.fixture(scope="module")
def quant_and_f(cpu_vqvae):
    q = cpu_vqvae.quantize
    f = cpu_vqvae.encode_features(_maps(3)).detach()
    return q, f


def test_indices_fhat_and_teacher_input_agree(quant_and_f):
    q, f = quant_and_f
    idx = q.f_to_indices(f)
    assert [tuple(i.shape) for i in idx] == [(3, pn, pn) for pn in q.patch_nums]
    assert all(i.dtype == torch.int64 for i in idx)
    f_hat = q.indices_to_fhat(idx)
    q.eval()
    f_hat_fwd, _, hits = q(f)
    assert torch.allclose(f_hat, f_hat_fwd, atol=1e-5)  # forward's value is the hard reconstruction
    assert hits.sum(1).tolist() == [3.0 * pn * pn for pn in q.patch_nums]
    assert [r.shape for r in q.residuals_per_scale(f)] == [(3 * pn * pn, q.z_channels) for pn in q.patch_nums]
    x = q.indices_to_teacher_input(idx)
    assert x.shape == (3, q.num_tokens - 1, q.z_channels)
    # Step-by-step inference input (next_scale_input) rebuilds the same teacher input and f_hat.
    chunks, f_acc = q.split_scales(x, include_first=False), torch.zeros_like(f)
    for si in range(q.num_scales):
        f_acc, nxt = q.next_scale_input(si, f_acc, q.indices_to_embedding(idx[si]))
        if si < q.num_scales - 1:
            assert torch.allclose(nxt.flatten(2).transpose(1, 2), chunks[si], atol=1e-5), f"scale {si + 1}"
    assert torch.allclose(f_acc, f_hat, atol=1e-5)
    # The teacher entry of scale 1 is f_hat after scale 0 (a lifted 1x1 code) area-pooled to 2x2.
    h0 = q.phi(0)(F.interpolate(q.indices_to_embedding(idx[0]), size=f.shape[-2:], mode="bicubic"))
    assert torch.allclose(chunks[0], F.adaptive_avg_pool2d(h0, 2).flatten(2).transpose(1, 2), atol=1e-5)


def test_soft_path_equals_hard_path_for_one_hot_and_has_gradients(cpu_vqvae, quant_and_f):
    q, f = quant_and_f
    idx = q.f_to_indices(f)
    one_hot = [F.one_hot(i.flatten(1), q.vocab_size).float() for i in idx]
    soft = q.soft_teacher_input_and_fhat(one_hot)
    assert torch.allclose(soft.x_BLCv_wo_first_l, q.indices_to_teacher_input(idx), atol=1e-5)
    assert torch.allclose(soft.f_hat_BChw, q.indices_to_fhat(idx), atol=1e-5)
    # Logits -> softmax -> soft f_hat -> decoded map -> loss: every scale's logits get a gradient.
    logits = [torch.randn(3, pn * pn, q.vocab_size, requires_grad=True) for pn in q.patch_nums]
    out = q.soft_teacher_input_and_fhat([lg.softmax(-1) for lg in logits])
    decoded = cpu_vqvae.fhat_to_images(out.f_hat_BChw, clamp=False)
    decoded.square().mean().backward()
    assert all(lg.grad is not None and lg.grad.abs().sum() > 0 for lg in logits)


def test_encode_teacher_input_is_straight_through(quant_and_f):
    q, f = quant_and_f
    f = f.clone().requires_grad_(True)
    out = q.encode_teacher_input(f)
    idx = q.f_to_indices(f)
    assert all(torch.equal(a, b) for a, b in zip(out.indices, idx, strict=True))
    assert torch.allclose(out.x_BLCv_wo_first_l, q.indices_to_teacher_input(idx), atol=1e-5)
    assert torch.allclose(out.f_hat_BChw, q.indices_to_fhat(idx), atol=1e-5)
    # d(sum of the scale-s entry)/df is the area pooling's adjoint: pn^2 / H^2 per element for s = 1 (2x2 of 8x8).
    bg = 0
    sl = out.x_BLCv_wo_first_l[:, bg: bg + 4].sum()
    (grad,) = torch.autograd.grad(sl, f, retain_graph=True)
    assert torch.allclose(grad, torch.full_like(grad, 4 / 64))
    (grad_fhat,) = torch.autograd.grad(out.f_hat_BChw.sum(), f)
    assert torch.allclose(grad_fhat, torch.ones_like(grad_fhat))


def test_frozen_codes_take_one_pass_with_the_same_teacher_input(quant_and_f):
    q, f = quant_and_f
    f = f.clone().requires_grad_(True)
    assert q._codes_train()
    trainable = q.encode_teacher_input(f)
    try:
        q.requires_grad_(False)  # as NSactor freezes its tokenizer: the one-pass path
        assert not q._codes_train()
        frozen = q.encode_teacher_input(f)
    finally:
        q.requires_grad_(True)
    assert all(torch.equal(a, b) for a, b in zip(frozen.indices, trainable.indices, strict=True))
    assert torch.equal(frozen.x_BLCv_wo_first_l, trainable.x_BLCv_wo_first_l)
    assert torch.equal(frozen.f_hat_BChw, trainable.f_hat_BChw)
    assert not frozen.x_BLCv_wo_first_l.detach().requires_grad
    w = torch.randn_like(trainable.x_BLCv_wo_first_l)
    (g_frozen,) = torch.autograd.grad((frozen.x_BLCv_wo_first_l * w).sum(), f)
    (g_trainable,) = torch.autograd.grad((trainable.x_BLCv_wo_first_l * w).sum(), f)
    assert torch.allclose(g_frozen, g_trainable, atol=1e-6)  # the straight-through gradient is the same


def test_soft_fhat_of_all_tokens_equals_the_per_scale_path_with_gradients(quant_and_f):
    q, _ = quant_and_f
    torch.manual_seed(0)
    logits = torch.randn(3, q.num_tokens, q.vocab_size, requires_grad=True)
    probs = logits.softmax(-1)
    f_hat = q.soft_fhat(probs)
    ref = q.soft_teacher_input_and_fhat(q.split_scales(probs)).f_hat_BChw
    assert f_hat.shape == ref.shape and torch.allclose(f_hat, ref, atol=1e-5)
    w = torch.randn_like(ref)
    (g,) = torch.autograd.grad((f_hat * w).sum(), logits, retain_graph=True)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), logits)
    assert torch.allclose(g, g_ref, atol=1e-5) and g.abs().sum() > 0
    with pytest.raises(ValueError, match="probs must be"):
        q.soft_fhat(probs[:, 1:])


def test_training_forward_losses_gradients_and_ema(cpu_vqvae):
    q = MultiScaleQuantizer(64, 4, (1, 2, 4), beta=0.25)
    f = torch.randn(2, 4, 4, 4, requires_grad=True)
    q.train()
    f_hat, vq_loss, hits = q(f)
    # VAR's loss by hand: mean over scales of beta*|sg(f_hat_s) - f|^2 + |f_hat_s - sg(f)|^2 (same value).
    idx = q.f_to_indices(f)
    f_acc, expected = torch.zeros_like(f), 0.0
    for si in range(3):
        f_acc, _ = q.next_scale_input(si, f_acc, q.indices_to_embedding(idx[si]))
        expected += 1.25 * F.mse_loss(f_acc, f).item()
    assert vq_loss.item() == pytest.approx(expected / 3, rel=1e-5)
    (f_hat.sum() + vq_loss).backward()
    assert f.grad.abs().sum() > 0 and q.embedding.weight.grad.abs().sum() > 0
    assert q.quant_resi.qresi_ls[0].weight.grad.abs().sum() > 0
    assert torch.equal(q.ema_vocab_hit_SV, hits)  # first record copies
    q(f.detach())
    assert torch.allclose(q.ema_vocab_hit_SV, hits)  # 0.9 * h + 0.1 * h
    usage = q.codebook_usage()
    assert len(usage) == 3 and all(0 < u <= 100 for u in usage)
    q.eval()
    before = q.ema_vocab_hit_SV.clone()
    q(f.detach() * 3)
    assert torch.equal(q.ema_vocab_hit_SV, before)  # eval never touches the statistics


def test_quantizer_input_validation(quant_and_f):
    q, f = quant_and_f
    with pytest.raises(ValueError, match=r"\[B, 16, 8, 8\]"):
        q.f_to_indices(f[:, :, :4])
    with pytest.raises(TypeError, match="integer"):
        q.indices_to_embedding(torch.zeros(1, 2, 2))
    with pytest.raises(ValueError, match="all 6 scales"):
        q.soft_teacher_input_and_fhat([torch.zeros(1, 1, q.vocab_size)])
    with pytest.raises(ValueError, match="si must be"):
        q.next_scale_input(6, f, f)


# ---- VQVAE API ---------------------------------------------------------------------------------


def test_cpu_vqvae_encode_decode_roundtrip_shapes(cpu_vqvae):
    maps = _maps(2)
    idx = cpu_vqvae.encode_to_indices(maps)
    assert [tuple(i.shape) for i in idx] == [(2, pn, pn) for pn in cpu_vqvae.config.patch_nums]
    assert all(0 <= int(i.min()) and int(i.max()) < 512 for i in idx)
    out = cpu_vqvae.decode_indices(idx)
    assert out.shape == maps.shape and out.min() >= -1 and out.max() <= 1
    f_hat = cpu_vqvae.quantize.indices_to_fhat(idx)
    assert torch.equal(cpu_vqvae.fhat_to_images(f_hat), out)
    recon, vq_loss = cpu_vqvae(maps)
    assert recon.shape == maps.shape and vq_loss.dim() == 0
    recon, vq_loss, hits = cpu_vqvae(maps, return_hits=True)
    assert hits.shape == (6, 512)


def test_vqvae_input_validation(cpu_vqvae):
    with pytest.raises(ValueError, match=r"\[B, 3, 64, 64\]"):
        cpu_vqvae.encode_to_indices(torch.zeros(1, 3, 32, 32))
    with pytest.raises(TypeError, match="float"):
        cpu_vqvae.encode_to_indices(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


def test_small_custom_config_4x_down():
    cfg = VQVAEConfig(vocab_size=32, z_channels=8, ch=16, ch_mult=(1, 2, 2), num_res_blocks=1, image_size=32,
                      patch_nums=(1, 2, 4, 8), norm_groups=8, share_quant_resi=0, using_sa=False)
    vae = MultiScaleVQVAE(cfg).eval()
    maps = _maps(2, size=32)
    idx = vae.encode_to_indices(maps)
    assert [i.shape[-1] for i in idx] == [1, 2, 4, 8]
    assert vae.decode_indices(idx).shape == (2, 3, 32, 32)
    assert len(vae.encoder.down[-1].attn) == 0 and not isinstance(vae.encoder.mid.attn_1, torch.nn.Identity)


def test_config_dict_roundtrip():
    c = VQVAEConfig.cpu()
    assert VQVAEConfig(**c.to_dict()) == c
    assert dataclasses.asdict(c) == c.to_dict()
