"""The step-time ratio compare.py's equal-wall-time budget uses: both models' real training steps, interleaved."""

import pytest
import torch
from nsactor.agents import keys as A
from nsactor.agents.benchmarks import _train_step_of, cpu_variant, observation_batch, step_time_ratio
from nsactor.agents.training import language_encoder
from nsactor.modules.teachers import SemanticLabelTeacher


def test_step_time_ratio_times_both_models():
    r = step_time_ratio(batch_size=2, rounds=1, calls=1)
    assert set(r["ms"]) == {"var", "none"} and all(v > 0 for v in r["ms"].values())
    assert r["ratio"] == r["ms"]["var"] / r["ms"]["none"] and r["batch_size"] == 2


def test_cpu_variant_applies_nested_overrides_and_trains():
    small = {"map_size": 8, "vqvae": {"image_size": 8, "patch_nums": [1, 2, 4]},
             "transformer": {"patch_nums": [1, 2, 4]}}
    cfg = cpu_variant("var", small)
    assert cfg.map_size == 8 and cfg.vqvae.patch_nums == (1, 2, 4) and cfg.transformer.patch_nums == (1, 2, 4)
    assert cpu_variant("none", small).predictor == "none" and cpu_variant("var").map_size == 16
    with pytest.raises(KeyError, match="model.overrides.map_sise"):
        cpu_variant("var", {"map_sise": 8})

    torch.manual_seed(0)
    enc = language_encoder()
    batch, labels = observation_batch(2, nerf_views=0)
    actor, loss, step = _train_step_of(cfg, enc, SemanticLabelTeacher(labels, enc), batch)
    before = [p.detach().clone() for p in actor.refiner.module.transformer.parameters()]
    step()
    logits = actor.q_network(batch[:1].clone()).get(A.TOKEN_LOGITS)
    assert logits.shape[1] == 1 + 4 + 16  # the 8x8 map's three scales: 21 tokens
    after = actor.refiner.module.transformer.parameters()
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
