"""The paired comparison of two methods: episodes aligned per seed and task, the difference and its interval."""

from pathlib import Path

import numpy as np
import pytest
from nsactor.agents.comparison import (
    difference_markdown,
    fit_curves,
    fit_markdown,
    fit_summary,
    fit_through_training,
    paired_difference,
    paired_strata,
    per_seed_success,
    training_fit,
    trajectory_markdown,
)


def _episodes(successes: dict[str, list[bool]], eval_seed: int = 1000) -> list[dict]:
    return [{"task": t, "index": i, "seed": eval_seed + 17 * i + len(t), "success": s}
            for t, ss in successes.items() for i, s in enumerate(ss)]


def test_identical_methods_differ_by_zero_with_a_zero_interval():
    eps = {0: _episodes({"a": [True, False, True, False], "b": [False, False, True, True]})}
    d = paired_difference(eps, eps, n_boot=500)
    assert d["mean"] == 0.0 and d["ci_low"] == 0.0 and d["ci_high"] == 0.0  # paired: shared variation cancels
    assert d["episodes"] == 8 and d["per_seed"] == {0: 0.0}


def test_difference_is_mean_over_tasks_then_seeds_and_the_interval_brackets_it():
    rng = np.random.default_rng(0)
    a, b = {}, {}
    for s in (0, 1, 2):
        xa = {t: list(rng.random(25) < 0.6) for t in ("t1", "t2")}
        xb = {t: [x and rng.random() < 0.5 for x in xa[t]] for t in xa}  # B succeeds only where A does, half as often
        a[s], b[s] = _episodes(xa), _episodes(xb)
    d = paired_difference(a, b, n_boot=2000)
    def rate(eps, t):
        return np.mean([e["success"] for e in eps if e["task"] == t])

    expected = np.mean([np.mean([rate(a[s], t) - rate(b[s], t) for t in ("t1", "t2")]) for s in (0, 1, 2)])
    assert d["mean"] == pytest.approx(expected)
    assert 0 < d["ci_low"] < d["mean"] < d["ci_high"]  # B never beats A on a scene: the interval is above zero
    assert set(d["per_task"]) == {"t1", "t2"} and set(d["per_seed"]) == {0, 1, 2}


def test_episodes_that_do_not_pair_up_are_refused():
    a = {0: _episodes({"a": [True, False]})}
    with pytest.raises(ValueError, match="different tasks"):
        paired_strata(a, {0: _episodes({"b": [True, False]})})
    with pytest.raises(ValueError, match="eval.seed"):
        paired_strata(a, {0: _episodes({"a": [True, False]}, eval_seed=5)})
    with pytest.raises(ValueError, match="no training seed in common"):
        paired_strata(a, {1: a[0]})
    with pytest.raises(ValueError, match="level"):
        paired_difference(a, a, level=1.5)


def test_only_seeds_both_methods_have_are_paired():
    a = {0: _episodes({"a": [True, True]}), 1: _episodes({"a": [True, True]})}
    b = {0: _episodes({"a": [False, True]})}
    d = paired_difference(a, b, n_boot=100)
    assert d["per_seed"] == {0: 0.5} and d["episodes"] == 2


def test_per_seed_success_and_markdown():
    runs = [{"method": "NSactor", "seed": 0, "final": {"a": 0.5, "b": 0.25}, "generalization": {}},
            {"method": "NSactor", "seed": 1, "final": {"a": 1.0, "b": 0.0}, "generalization": {}}]
    s = per_seed_success(runs)
    assert s["NSactor"]["0"]["mean"] == 0.375 and s["NSactor"]["1"]["tasks"] == {"a": 1.0, "b": 0.0}
    d = paired_difference({0: _episodes({"a": [True, True]})}, {0: _episodes({"a": [False, True]})}, n_boot=50)
    text = difference_markdown(d, "NSactor", "predictor=none", "Paired difference")
    assert "+50.0 points" in text and "| 0 | +50.0 |" in text


def _log(run: Path, name: str, values: list[float]):
    folder = run / "logs" / "train" / "scalars" / "train"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.csv").write_text("".join(f"{25 * (i + 1)},{v}\n" for i, v in enumerate(values)))


def test_training_fit_means_the_last_fraction_of_each_logged_head(tmp_path):
    _log(tmp_path, "acc_rot_1", [0.0] * 90 + [0.5] * 10)  # steps 25 .. 2500: the last 10% are steps > 2250
    _log(tmp_path, "vns_ratio", [0.01, 0.03])
    fit = training_fit(tmp_path, last=0.1)
    assert fit == pytest.approx({"acc_rot_1": 0.5, "vns_ratio": 0.03})  # heads it did not log are left out
    assert training_fit(tmp_path, last=1.0)["acc_rot_1"] == pytest.approx(0.05)
    summary = fit_summary({"NSactor": {0: {"acc_rot_1": 0.5}, 1: {"acc_rot_1": 0.7}}})
    assert summary["NSactor"]["acc_rot_1"] == pytest.approx({"mean": 0.6, "std": 0.1, "seeds": 2})
    assert "| NSactor | 0.600 +- 0.100 |" in fit_markdown(summary, "fit")
    with pytest.raises(ValueError, match="last must be a fraction in \\(0, 1\\], got 0"):
        training_fit(tmp_path, last=0)


def test_fit_through_training_means_the_window_before_each_point_and_is_drawn(tmp_path):
    _log(tmp_path, "acc_token", [0.1] * 25 + [0.2] * 25 + [0.3] * 25 + [0.4] * 25)  # steps 25 .. 2500
    _log(tmp_path, "vns_ratio", [0.05] * 100)
    traj = fit_through_training(tmp_path, fractions=(0.25, 0.5, 1.0), window=0.1)
    assert traj[0.25] == pytest.approx({"acc_token": 0.1, "vns_ratio": 0.05})
    assert traj[0.5]["acc_token"] == pytest.approx(0.2) and traj[1.0]["acc_token"] == pytest.approx(0.4)
    text = trajectory_markdown({"NSactor": {0: traj}}, "through", keys=("acc_token", "acc_rot_1"))
    assert "| NSactor | 25% | 0.100 | - |" in text and "| NSactor | 100% | 0.400 | - |" in text
    fit_curves({"NSactor": [tmp_path]}, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="window=0"):
        fit_through_training(tmp_path, window=0)
