"""Parallel evaluation: outcomes independent of the number of workers; crashes and hangs are survived."""

import functools
import os
import time

import pytest
from nsactor.envs import keys as K
from nsactor.envs.data import EvalConfig, evaluate_policy
from nsactor.envs.experts import ExpertPolicy
from nsactor.envs.seeding import episode_seeds

TASKS = ["phone_on_base", "slide_block_to_color_target"]
ENV = dict(cameras=(), nerf_views=0)


class FlakyPolicy(ExpertPolicy):
    """The expert, except on one scene where it crashes the process or hangs."""

    def __init__(self, bad_seed: int, mode: str):
        super().__init__()
        self.bad_seed, self.mode = bad_seed, mode

    def forward(self, td):
        if int(td[K.EPISODE_SEED]) == self.bad_seed:
            if self.mode == "crash":
                os._exit(3)
            time.sleep(3600)
        return super().forward(td)


def _cfg(workers, **kw):
    return EvalConfig(tasks=TASKS, episodes_per_task=3, workers=workers, seed=4, env_kwargs=ENV, progress=False, **kw)


def test_same_outcomes_with_one_and_two_workers():
    one = evaluate_policy(ExpertPolicy, _cfg(1))
    two = evaluate_policy(ExpertPolicy, _cfg(2))
    key = lambda r: (r["task"], r["index"], r["seed"], r["success"], r["keyframes"])  # noqa: E731
    assert [key(r) for r in one["episodes"]] == [key(r) for r in two["episodes"]]
    assert one["mean_success"] == 1.0
    assert set(one["tasks"]) == set(TASKS)
    assert one["tasks"]["phone_on_base"]["mean_keyframes"] == 5.0


@pytest.mark.parametrize("mode", ["crash", "hang"])
def test_crashed_or_hung_worker_is_restarted_and_counted_as_failure(mode):
    bad = episode_seeds(4, "phone_on_base", 3)[1]
    # one worker, so that episodes remain after the bad one and the worker must be restarted to finish them
    res = evaluate_policy(functools.partial(FlakyPolicy, bad, mode), _cfg(1, episode_timeout=8.0))
    eps = {(r["task"], r["index"]): r for r in res["episodes"]}
    assert len(eps) == 6
    failed = eps[("phone_on_base", 1)]
    assert not failed["success"] and {"crash": "crash", "hang": "timeout"}[mode] in failed["error"]
    assert all(r["success"] for k, r in eps.items() if k != ("phone_on_base", 1))
    assert res["worker_restarts"] >= 1
