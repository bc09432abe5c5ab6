"""Tests for the language-conditioned next-scale transformer (cpu preset unless stated)."""

import dataclasses

import pytest
import torch
from nsactor.modules.next_scale_transformer import (
    NextScaleTransformer,
    NextScaleTransformerConfig,
    sample_top_k_top_p,
)
from nsactor.modules.vqvae import MultiScaleQuantizer, MultiScaleVQVAE, VQVAEConfig


@pytest.fixture(scope="module")
def cfg() -> NextScaleTransformerConfig:
    # No stochastic depth so train/eval differ only by condition dropout.
    return dataclasses.replace(NextScaleTransformerConfig.cpu(), drop_path_rate=0.0)


@pytest.fixture(scope="module")
def quantizer() -> MultiScaleQuantizer:
    torch.manual_seed(0)
    c = VQVAEConfig.cpu()
    return MultiScaleQuantizer(c.vocab_size, c.z_channels, c.patch_nums, beta=c.beta, quant_resi=c.quant_resi,
                               share_quant_resi=c.share_quant_resi).eval()


def _model(cfg: NextScaleTransformerConfig, seed: int = 0) -> NextScaleTransformer:
    torch.manual_seed(seed)
    model = NextScaleTransformer(cfg).eval()
    # VAR's init makes the blocks near-identity (gamma ~1e-3) and the head tiny; scale them up so that
    # attention paths actually change the logits and the tests below can detect leaks.
    with torch.no_grad():
        for block in model.blocks:
            block.ada_lin[-1].weight.normal_(0, 0.05)
            block.ada_lin[-1].bias.fill_(0.5)
        model.head.weight.normal_(0, 0.1)
    return model


def _inputs(cfg, quantizer, B=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    indices = [torch.randint(cfg.vocab_size, (B, pn, pn), generator=g) for pn in cfg.patch_nums]
    cond_BD = torch.randn(B, cfg.cond_dim, generator=g)
    with torch.no_grad():
        x = quantizer.indices_to_teacher_input(indices)
    return cond_BD, x, indices


def test_config_defaults_follow_var():
    c = NextScaleTransformerConfig.paper()
    assert (c.depth, c.width, c.num_heads) == (8, 512, 8)
    assert c.num_tokens == 680 and c.first_l == 1
    assert c.drop_path_rate == pytest.approx(0.1 * 8 / 24)
    cpu = NextScaleTransformerConfig.cpu()
    q = VQVAEConfig.cpu()
    assert (cpu.vocab_size, cpu.z_channels, cpu.patch_nums) == (q.vocab_size, q.z_channels, q.patch_nums)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"width": 100, "num_heads": 3}, "divisible"),
        ({"patch_nums": (1, 3, 2)}, "increasing"),
        ({"patch_nums": (4,)}, "at least 2"),
        ({"cond_drop_rate": 1.0}, "cond_drop_rate"),
        ({"depth": 0}, "depth"),
    ],
)
def test_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NextScaleTransformerConfig(**kwargs)


def test_forward_shape_and_input_validation(cfg, quantizer):
    model = _model(cfg)
    cond_BD, x, _ = _inputs(cfg, quantizer)
    assert model(cond_BD, x).shape == (3, cfg.num_tokens, cfg.vocab_size)
    with pytest.raises(ValueError, match="x_BLCv_wo_first_l"):
        model(cond_BD, x[:, :-1])
    with pytest.raises(ValueError, match="cond_BD"):
        model(cond_BD[:, :-1], x)
    with pytest.raises(TypeError, match="float"):
        model(cond_BD.long(), x)


def test_block_causal_finer_scale_never_changes_coarser_logits(cfg, quantizer):
    model = _model(cfg)
    cond_BD, x, _ = _inputs(cfg, quantizer)
    base = model(cond_BD, x)
    # Perturb the inputs of scale s (token range [bg, ed) of the full sequence; x lacks the first token).
    for s in range(1, len(cfg.patch_nums)):
        bg, ed = model.begin_ends[s]
        x2 = x.clone()
        x2[:, bg - cfg.first_l: ed - cfg.first_l] += torch.randn_like(x2[:, bg - cfg.first_l: ed - cfg.first_l])
        out = model(cond_BD, x2)
        assert torch.equal(out[:, :bg], base[:, :bg]), f"scale {s} input leaked into coarser logits"
        assert (out[:, bg:ed] - base[:, bg:ed]).abs().max() > 1e-4, f"scale {s} input has no effect on itself"


def test_block_causal_via_gradients(cfg, quantizer):
    model = _model(cfg)
    cond_BD, x, _ = _inputs(cfg, quantizer)
    x = x.clone().requires_grad_(True)  # a leaf: _inputs builds x under no_grad
    bg, ed = model.begin_ends[2]  # logits of scale 2 (3x3)
    model(cond_BD, x)[:, bg:ed].sum().backward()
    g = x.grad.abs().sum(dim=(0, 2))
    assert (g[: ed - cfg.first_l] > 0).all()  # every token of scales 1..2 feeds scale 2
    assert (g[ed - cfg.first_l:] == 0).all()  # nothing finer does


def test_teacher_forced_equals_kv_cached(cfg, quantizer):
    model = _model(cfg)
    cond_BD, x, _ = _inputs(cfg, quantizer)
    full = model(cond_BD, x)
    per_scale = model.forward_cached(cond_BD, quantizer.split_scales(x, include_first=False))
    assert len(per_scale) == len(cfg.patch_nums)
    assert (torch.cat(per_scale, dim=1) - full).abs().max() <= 1e-4
    partial = model.forward_cached(cond_BD, quantizer.split_scales(x, include_first=False)[:2])
    assert len(partial) == 3 and torch.allclose(partial[2], per_scale[2], atol=1e-5)


def test_condition_dropout_uses_null_token(cfg, quantizer):
    model = _model(cfg)
    cond_BD, x, _ = _inputs(cfg, quantizer)
    drop = torch.tensor([True, False, True])
    out = model(cond_BD, x, drop_cond_B=drop)
    # Dropped rows equal what any other condition gives when dropped: only the null token is used.
    other = model(torch.randn_like(cond_BD), x, drop_cond_B=torch.ones(3, dtype=torch.bool))
    assert torch.equal(out[drop], other[drop])
    assert torch.allclose(out[~drop], model(cond_BD, x)[~drop])
    tok = model.embed_condition(cond_BD, drop)
    assert torch.equal(tok[0], model.null_cond[0]) and not torch.equal(tok[1], model.null_cond[0])
    # Train mode drops at random with cond_drop_rate; eval never does.
    model.train()
    torch.manual_seed(0)
    n_null = sum(int((model.embed_condition(torch.randn(64, cfg.cond_dim)) == model.null_cond).all(1).sum())
                 for _ in range(10))
    assert 20 <= n_null <= 110  # 640 draws at p = 0.1: expectation 64
    model.eval()
    assert not (model.embed_condition(torch.randn(64, cfg.cond_dim)) == model.null_cond).all(1).any()


def test_changing_the_condition_changes_logits(cfg, quantizer):
    torch.manual_seed(0)
    model = NextScaleTransformer(cfg).eval()  # plain VAR init
    cond_BD, x, _ = _inputs(cfg, quantizer)
    a, b = model(cond_BD, x), model(cond_BD.roll(1, dims=0), x)
    assert (a - b).abs().amax(dim=(1, 2)).min() > 1e-6


def test_gradients_reach_all_parameters(cfg, quantizer):
    model = _model(cfg).train()
    cond_BD, x, indices = _inputs(cfg, quantizer)
    targets_BL = torch.cat([i.flatten(1) for i in indices], dim=1)
    logits = model(cond_BD, x, drop_cond_B=torch.tensor([True, False, False]))
    torch.nn.functional.cross_entropy(logits.transpose(1, 2), targets_BL).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing


def test_generate_shapes_determinism_and_cfg(cfg, quantizer):
    model = _model(cfg)
    cond_BD = torch.randn(2, cfg.cond_dim)
    out = model.generate(cond_BD, quantizer, cfg=1.5, top_k=50, top_p=0.9, generator=torch.Generator().manual_seed(3))
    assert [tuple(i.shape) for i in out.indices] == [(2, pn, pn) for pn in cfg.patch_nums]
    assert all(i.dtype == torch.int64 and 0 <= i.min() and i.max() < cfg.vocab_size for i in out.indices)
    assert out.f_hat_BChw.shape == (2, cfg.z_channels, cfg.patch_nums[-1], cfg.patch_nums[-1])
    # f_hat is exactly what the quantizer builds from the sampled indices.
    assert torch.allclose(out.f_hat_BChw, quantizer.indices_to_fhat(out.indices), atol=1e-5)
    again = model.generate(cond_BD, quantizer, cfg=1.5, top_k=50, top_p=0.9,
                           generator=torch.Generator().manual_seed(3))
    assert all(torch.equal(a, b) for a, b in zip(out.indices, again.indices, strict=True))
    # top_k=1 is greedy: the result is the argmax chain of the KV-cached teacher-forced logits.
    greedy = model.generate(cond_BD, quantizer, cfg=0.0, top_k=1)
    x = quantizer.indices_to_teacher_input(greedy.indices)
    logits = model.forward_cached(cond_BD, quantizer.split_scales(x, include_first=False))
    for si, (idx, lg) in enumerate(zip(greedy.indices, logits, strict=True)):
        assert torch.equal(idx.flatten(1), lg.argmax(-1)), f"scale {si}"


def test_generate_rejects_mismatched_quantizer(cfg):
    model = _model(cfg)
    other = MultiScaleQuantizer(256, 16, cfg.patch_nums)
    with pytest.raises(ValueError, match="does not match"):
        model.generate(torch.randn(1, cfg.cond_dim), other)


def test_sample_top_k_top_p_filters():
    logits = torch.tensor([[[0.0, 1.0, 2.0, 3.0]]]).expand(1, 500, 4)
    g = torch.Generator().manual_seed(0)
    assert set(sample_top_k_top_p(logits, top_k=2, generator=g).unique().tolist()) == {2, 3}
    # softmax([0,1,2,3]) = [.032, .087, .237, .644]: top_p 0.5 keeps only the top token.
    assert set(sample_top_k_top_p(logits, top_p=0.5, generator=g).unique().tolist()) == {3}
    assert set(sample_top_k_top_p(logits, generator=g).unique().tolist()) == {0, 1, 2, 3}


def test_init_follows_var():
    cfg = NextScaleTransformerConfig.cpu()
    torch.manual_seed(0)
    model = NextScaleTransformer(cfg).requires_grad_(False)
    C = cfg.width
    std = (1 / C / 3) ** 0.5
    w = model.blocks[0].ada_lin[-1].weight
    assert w[: 2 * C].std() == pytest.approx(std * cfg.init_adaln_gamma, rel=0.2)  # gamma rows
    assert w[2 * C:].std() == pytest.approx(std * cfg.init_adaln, rel=0.2)  # scale/shift rows
    assert model.head.weight.std() == pytest.approx(std * cfg.init_head, rel=0.2)
    assert model.blocks[0].ffn.fc2.weight.std() == pytest.approx(std / (2 * cfg.depth) ** 0.5, rel=0.2)
    assert torch.allclose(model.blocks[0].attn.scale_mul_1H11.exp(), torch.tensor(4.0))


def test_shared_aln_variant_runs(quantizer):
    cfg = dataclasses.replace(NextScaleTransformerConfig.cpu(), shared_aln=True)
    model = NextScaleTransformer(cfg).eval()
    cond_BD, x, _ = _inputs(cfg, quantizer, B=2)
    full = model(cond_BD, x)
    cached = torch.cat(model.forward_cached(cond_BD, quantizer.split_scales(x, include_first=False)), dim=1)
    assert (full - cached).abs().max() <= 1e-4
    assert not hasattr(model.blocks[0], "ada_lin") and model.blocks[0].ada_gss.shape == (1, 1, 6, cfg.width)


def _expected_param_count(c: NextScaleTransformerConfig) -> int:
    C, V, D, S, L, H = c.width, c.vocab_size, c.cond_dim, len(c.patch_nums), c.num_tokens, c.num_heads
    hidden = round(C * c.mlp_ratio)
    block = 3 * C * C + 2 * C + H + (C * C + C) + (C * hidden + hidden) + (hidden * C + C) + (C * 6 * C + 6 * C)
    embeds = (c.z_channels * C + C) + (D * C + C) + C + c.first_l * C + L * C + S * C
    head = (C * 2 * C + 2 * C) + (C * V + V)
    return c.depth * block + embeds + head


def test_paper_parameter_count():
    cfg = NextScaleTransformerConfig.paper()
    model = NextScaleTransformer(cfg)
    n = sum(p.numel() for p in model.parameters())
    print(f"NextScaleTransformer paper (depth 8, width 512): {n:,} parameters")
    assert n == _expected_param_count(cfg)
    assert 40e6 < n < 42e6
    cpu = NextScaleTransformerConfig.cpu()
    n_cpu = sum(p.numel() for p in NextScaleTransformer(cpu).parameters())
    print(f"NextScaleTransformer cpu preset: {n_cpu:,} parameters")
    assert n_cpu == _expected_param_count(cpu)


def test_decoded_loss_reaches_transformer_through_soft_path(cfg):
    # NSactor's path: teacher-forced logits -> softmax -> expected code embeddings -> f_hat -> decoded map.
    torch.manual_seed(0)
    vqvae = MultiScaleVQVAE(VQVAEConfig.cpu()).eval().requires_grad_(False)
    model = NextScaleTransformer(cfg).train()
    maps = torch.rand(2, 3, 64, 64) * 2 - 1
    teacher = vqvae.quantize.encode_teacher_input(vqvae.encode_features(maps))
    logits = model(torch.randn(2, cfg.cond_dim), teacher.x_BLCv_wo_first_l)
    soft = vqvae.quantize.soft_teacher_input_and_fhat([lg.softmax(-1) for lg in vqvae.quantize.split_scales(logits)])
    loss = vqvae.fhat_to_images(soft.f_hat_BChw, clamp=False).square().mean()
    loss.backward()
    assert model.head.weight.grad.abs().sum() > 0
    assert model.blocks[0].attn.mat_qkv.weight.grad.abs().sum() > 0
