"""Vocabulary whitening: identity before fit, the geometry it promises after, out-of-span scaling, bad input."""

import pytest
import torch
from nsactor.modules.language import VocabularyWhitening, VocabularyWhiteningConfig


def _fit(E, shrink=0.0):
    return VocabularyWhitening(VocabularyWhiteningConfig(dim=E.shape[1], shrink=shrink)).fit(E)


def test_identity_before_fit():
    m = VocabularyWhitening(VocabularyWhiteningConfig(dim=8))
    x = torch.randn(3, 8)
    assert torch.equal(m(x), x) and int(m.fitted_on) == 0


def test_two_close_sentences_become_opposite_unit_vectors():
    # two embeddings that share almost everything (a task's two variations): whitened, they are +-u, |u| = 1
    g = torch.Generator().manual_seed(0)
    common = torch.randn(16, generator=g) * 5
    d = torch.randn(16, generator=g) * 0.05
    E = torch.stack([common + d, common - d])
    y = _fit(E)(E)
    assert torch.allclose(y[0], -y[1], atol=1e-5)
    assert torch.allclose(y.norm(dim=-1), torch.ones(2), atol=1e-4)
    assert float(torch.nn.functional.cosine_similarity(y[0], d, dim=0)) > 0.999
    rel = lambda a, b: float((a - b).norm() / (0.5 * (a.norm() + b.norm())))  # noqa: E731
    assert rel(E[0], E[1]) < 0.05 and rel(y[0], y[1]) > 1.9


def test_full_whitening_makes_the_vocabulary_a_regular_simplex_and_shrink_keeps_similarity():
    g = torch.Generator().manual_seed(1)
    E = torch.randn(6, 32, generator=g) @ torch.diag(torch.linspace(0.01, 3, 32))
    E[1] = E[0] + 0.01 * torch.randn(32, generator=g)  # two near-synonyms
    dist = torch.cdist(_fit(E, 0.0)(E), _fit(E, 0.0)(E))
    off = dist[~torch.eye(6, dtype=torch.bool)]
    assert float(off.max() - off.min()) < 1e-3 * float(off.mean())
    d = torch.cdist(_fit(E, 1.0)(E), _fit(E, 1.0)(E))
    assert float(d[0, 1]) < 0.5 * float(d[0, 2:].min())  # with shrinkage the near-synonyms stay close


def test_unspanned_directions_get_the_mean_direction_scale_and_one_string_is_only_centred():
    E = torch.zeros(3, 4)
    E[1, 0], E[2, 1] = 1.0, 1.0
    m = _fit(E, shrink=0.5)
    lam = torch.linalg.eigvalsh(torch.cov(E.T, correction=0))
    lam = lam[lam > 1e-6]
    expected = float((lam.mean() * 1.5).rsqrt())
    e3 = torch.tensor([0.0, 0.0, 0.0, 1.0])
    assert float((m(e3 + m.mean_L)).norm()) == pytest.approx(expected, rel=1e-5)
    one = _fit(torch.ones(1, 4) * 3)
    assert torch.allclose(one(torch.ones(2, 4) * 3), torch.zeros(2, 4))
    assert int(one.fitted_on) == 1


def test_bad_input_names_the_value():
    with pytest.raises(ValueError, match="shrink"):
        VocabularyWhiteningConfig(dim=4, shrink=-1.0)
    with pytest.raises(ValueError, match="dim"):
        VocabularyWhiteningConfig(dim=0)
    m = VocabularyWhitening(VocabularyWhiteningConfig(dim=4))
    with pytest.raises(ValueError, match=r"\[N, 4\]"):
        m.fit(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="finite"):
        m.fit(torch.full((2, 4), float("nan")))
    with pytest.raises(ValueError, match="size 4"):
        m(torch.zeros(2, 3))
