"""``MultiTaskEnv``: one env process that holds several tasks and switches between them at reset.

Parallel collection and evaluation over many tasks then spawn workers once (a spawned worker costs seconds)
instead of once per task. All tasks share the same observation/action specs (same cameras and views), so the
env is batch-compatible inside ``ParallelEnv``. The task of an episode is chosen by ``task_id`` (registry id) in
the reset tensordict, the scene by ``episode_seed``; without them tasks cycle in order and seeds are drawn from
the env generator.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from . import keys as K
from .registry import make_env, task_id


class MultiTaskEnv(EnvBase):
    def __init__(self, tasks: Sequence[str], seed: int | None = None, device="cpu", **env_kwargs):
        super().__init__(device=device, batch_size=torch.Size([]))
        if not tasks:
            raise ValueError("MultiTaskEnv needs at least one task")
        self.task_names = list(tasks)
        self._env_kwargs = env_kwargs
        self._envs: dict[int, EnvBase] = {}
        self._ids = [task_id(t) for t in self.task_names]
        self._cycle = 0
        self._rng = np.random.default_rng(seed)
        first = self._env(self._ids[0])
        self.current = first
        self.observation_spec = first.observation_spec.clone()
        self.action_spec = first.action_spec.clone()
        self.reward_spec = first.reward_spec.clone()
        self.done_spec = first.done_spec.clone()

    def _env(self, tid: int):
        if tid not in self._ids:
            known = dict(zip(self._ids, self.task_names, strict=True))
            raise ValueError(f"task_id {tid} is not one of this env's tasks {known}")
        if tid not in self._envs:
            self._envs[tid] = make_env(self.task_names[self._ids.index(tid)], **self._env_kwargs)
        return self._envs[tid]

    def task_env(self, task: str) -> EnvBase:
        """The ``PandaKeyframeEnv`` this env holds for ``task`` (built on first use)."""
        return self._env(task_id(task))

    def rand_action(self, tensordict=None):
        return self.current.rand_action(tensordict)

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        tid = None
        if tensordict is not None and K.TASK_ID in tensordict.keys():
            t = int(tensordict[K.TASK_ID].reshape(-1)[0])
            tid = t if t >= 0 else None
        if tid is None:
            tid = self._ids[self._cycle % len(self._ids)]
            self._cycle += 1
        self.current = self._env(tid)
        seed = None
        if tensordict is not None and K.EPISODE_SEED in tensordict.keys():
            s = int(tensordict[K.EPISODE_SEED].reshape(-1)[0])
            seed = s if s >= 0 else None
        if seed is None:
            seed = int(self._rng.integers(2**62))
        return self.current._reset(tensordict, seed=seed)  # the task env reads the rest (variation_offset)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.current._step(tensordict)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self._envs.values():
            env.close(raise_if_closed=False)
        super().close(raise_if_closed=raise_if_closed)
