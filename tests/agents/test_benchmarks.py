"""The step-time ratio compare.py's equal-wall-time budget uses: both models' real training steps, interleaved."""

from nsactor.agents.benchmarks import step_time_ratio


def test_step_time_ratio_times_both_models():
    r = step_time_ratio(batch_size=2, rounds=1, calls=1)
    assert set(r["ms"]) == {"var", "none"} and all(v > 0 for v in r["ms"].values())
    assert r["ratio"] == r["ms"]["var"] / r["ms"]["none"] and r["batch_size"] == 2
