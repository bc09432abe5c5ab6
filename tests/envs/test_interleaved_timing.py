"""interleaved_ms: every function timed in alternating rounds (the host's drift spread over all of them)."""

import pytest
from nsactor.envs.benchmarks import interleaved_ms


def test_rounds_alternate_and_every_call_is_timed():
    order = []
    ms = interleaved_ms({"a": lambda: order.append("a"), "b": lambda: order.append("b")}, rounds=3, calls=2,
                        warmup=1)
    assert order == ["a", "b"] + ["a", "a", "b", "b"] * 3  # warm-up, then alternating rounds
    assert set(ms) == {"a", "b"} and all(v >= 0 for v in ms.values())
    with pytest.raises(ValueError, match="rounds"):
        interleaved_ms({"a": lambda: None}, rounds=0)
