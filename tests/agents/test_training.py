"""Training helpers: the learning-rate schedule and the divergence guard of the train step."""

import pytest
import torch
from nsactor.agents.nsactor import LOSS_KEYS
from nsactor.agents.training import budget_fraction, learning_rate, train_step
from omegaconf import OmegaConf
from tensordict import TensorDict


class _Loss(torch.nn.Module):
    """A stand-in loss module: every named loss is ``w^2 * scale``."""

    def __init__(self, scale: float):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(()))
        self.scale = scale

    def forward(self, batch):
        return TensorDict({k: self.w**2 * self.scale for k in LOSS_KEYS}, batch_size=[])


def test_train_step_updates_and_stops_on_a_non_finite_loss():
    good = _Loss(1.0)
    opt = torch.optim.SGD(good.parameters(), lr=0.1)
    total, _ = train_step(good, opt, None, lr=0.1)
    assert float(total) == pytest.approx(len(LOSS_KEYS)) and float(good.w) < 1.0
    bad = _Loss(float("nan"))
    opt = torch.optim.SGD(bad.parameters(), lr=0.1)
    with pytest.raises(FloatingPointError, match="diverged.*lower train.lr"):
        train_step(bad, opt, None, lr=0.1)
    assert float(bad.w) == 1.0  # no step was taken


def test_budget_fraction_follows_whichever_limit_runs_out_first():
    assert budget_fraction(50, 100, 30.0, 60.0) == pytest.approx(0.5)
    assert budget_fraction(80, 100, 30.0, 60.0) == pytest.approx(0.8)  # the steps run out first
    assert budget_fraction(10, 100, 54.0, 60.0) == pytest.approx(0.9)  # the clock does
    assert budget_fraction(100, None, 30.0, 60.0) == pytest.approx(0.5)  # no step limit (probe with minutes)
    assert budget_fraction(25, 100, 1e6, None) == pytest.approx(0.25)  # no clock (probe with steps)


def test_learning_rate_warms_up_then_decays():
    cfg = OmegaConf.create({"lr": 1e-2, "lr_schedule": "cosine", "warmup_steps": 10})
    assert learning_rate(cfg, 0, 0.0) < learning_rate(cfg, 9, 0.01) <= 1e-2
    assert learning_rate(cfg, 500, 0.5) == pytest.approx(5e-3, rel=0.05)
    assert learning_rate(cfg, 999, 1.0) < 1e-4
