"""The worker side of the rollout engine (``rollout.py``): what one env worker holds and runs, for every pool."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ..multitask import MultiTaskEnv

Job = tuple[str, int, int]  # (task, index within the task, scene seed)
# Events a pool reports to the driver: ("ready", w) | ("done", w, job_id, result) | ("error", w, traceback text) |
# ("died", w, reason). "died" comes after every result the worker sent before it died.
Event = tuple


def limit_worker_threads(threads: int = 1) -> None:
    """Give one env worker process ``threads`` cores' worth of threads: torch's intra-op pool and Mesa llvmpipe's
    render threads (``LP_NUM_THREADS``; by default llvmpipe starts one per core in every worker, so W workers
    oversubscribe the machine: measured on 2 cores, 2 collection workers went from 90-109 to 110 demos/min).
    Call it in the worker before its first GL context; an ``LP_NUM_THREADS`` set by the user is kept."""
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    torch.set_num_threads(threads)


@dataclass(frozen=True)
class WorkerSpec:
    """What one worker holds and runs; picklable, built inside the worker process or actor."""

    tasks: tuple[str, ...]
    env_kwargs: dict
    policy_factory: Callable[[], Any]
    episode_fn: Callable  # episode_fn(env, policy, task, index, seed) -> result (picklable)
    threads: int = 1  # torch and llvmpipe threads per worker (fixed, so results do not depend on the engine)

    def build(self) -> RolloutWorker:
        return RolloutWorker(self)


class RolloutWorker:
    def __init__(self, spec: WorkerSpec):
        os.environ.setdefault("MUJOCO_GL", "egl")
        limit_worker_threads(spec.threads)
        self.policy = spec.policy_factory()
        self.env = MultiTaskEnv(list(spec.tasks), **spec.env_kwargs)
        self.episode_fn = spec.episode_fn

    def __call__(self, job: Job):
        task, index, seed = job
        with torch.no_grad():
            return self.episode_fn(self.env, self.policy, task, index, seed)

    def close(self) -> None:
        self.env.close()


