"""Fourier features of the time input: identity when off, the code it appends, consecutive steps told apart."""

import math

import pytest
import torch
from nsactor.modules.proprio import ProprioEncoding, ProprioEncodingConfig


def _time(k, budget=25):  # the env's PerAct time feature of keyframe k
    return (1.0 - k / (budget - 1)) * 2.0 - 1.0


def test_off_is_the_identity():
    x = torch.randn(3, 4)
    enc = ProprioEncoding(ProprioEncodingConfig())
    assert enc.cfg.out_dim == 4 and enc(x) is x


def test_appends_sin_and_cos_of_each_octave_after_the_raw_state():
    enc = ProprioEncoding(ProprioEncodingConfig(time_octaves=3))
    x = torch.tensor([[1.0, 0.04, 0.04, 0.25], [0.0, 0.01, 0.02, -0.5]])
    y = enc(x)
    assert y.shape == (2, 4 + 6) and enc.cfg.out_dim == 10
    assert torch.equal(y[:, :4], x)
    for j in range(3):
        phase = math.pi * 2**j * x[:, 3]
        assert torch.allclose(y[:, 4 + j], phase.sin(), atol=1e-6)
        assert torch.allclose(y[:, 7 + j], phase.cos(), atol=1e-6)


def test_consecutive_keyframes_far_apart_once_encoded():
    # raw: consecutive keyframes of a 25-keyframe budget differ by 0.083 in one input; with 4 octaves by >= 0.8,
    # and every one of the 25 steps has its own code
    enc = ProprioEncoding(ProprioEncodingConfig(time_octaves=4))
    x = torch.zeros(25, 4)
    x[:, 3] = torch.tensor([_time(k) for k in range(25)])
    raw_gap = (x[1:] - x[:-1]).norm(dim=-1)
    y = enc(x)
    gap = (y[1:] - y[:-1]).norm(dim=-1)
    assert float(raw_gap.max()) < 0.09 and float(gap.min()) > 0.8
    d = torch.cdist(y, y) + torch.eye(25) * 10
    assert float(d.min()) > 0.08  # no two steps share a code


def test_gradient_flows_to_the_time_input():
    enc = ProprioEncoding(ProprioEncodingConfig(time_octaves=2))
    x = torch.randn(4, 4, requires_grad=True)
    enc(x).sum().backward()
    assert x.grad is not None and bool((x.grad[:, 3] != 1.0).any())


@pytest.mark.parametrize("kwargs, match", [
    ({"time_octaves": -1}, "time_octaves must be an int in \\[0, 12\\], got -1"),
    ({"time_octaves": 2.5}, "time_octaves must be an int in \\[0, 12\\], got 2.5"),
    ({"dim": 0}, "dim must be an int >= 1, got 0"),
    ({"time_index": 4}, "time_index must be an int in \\[-4, 3\\], got 4"),
])
def test_bad_settings_name_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ProprioEncodingConfig(**kwargs)


def test_bad_shape_names_it():
    with pytest.raises(ValueError, match=r"proprio must be \[B, 4\], got \(2, 5\)"):
        ProprioEncoding(ProprioEncodingConfig(time_octaves=1))(torch.zeros(2, 5))
