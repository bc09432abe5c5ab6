"""Parallel, crash-tolerant evaluation of any TorchRL policy on fixed, seeded episodes (a use of the rollout engine:
the policy acts, the outcomes are kept).

Each worker (a local process or a Ray actor, ``rollout.py``) holds a :class:`~nsactor.envs.multitask.MultiTaskEnv`
and its own copy of the policy (built by a picklable ``policy_factory``) and runs whole episodes with TorchRL's
``env.rollout`` (at most ``max_keyframes`` steps, stopping at success). Episode ``i`` of task ``t`` always gets the
scene of ``episode_seeds(seed, t, n)[i]``, whichever worker runs it, and every worker uses the same number of torch
threads, so outcomes do not depend on the number of workers or the engine.

A worker that crashes or exceeds ``episode_timeout`` seconds on one episode is killed and replaced; that episode is
counted as a failure and reported (``"error"`` field), and the evaluation still finishes.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict

from .. import keys as K
from ..seeding import episode_seeds
from .rollout import EngineConfig, WorkerSpec, run_rollouts


@dataclass
class EvalConfig:
    tasks: Sequence[str]
    episodes_per_task: int = 25
    workers: int = 2
    seed: int = 0
    max_keyframes: int = 25  # PerAct / RLBench evaluation episode length
    episode_timeout: float = 600.0  # s of wall time for one episode before the worker counts as hung
    torch_threads: int = 1  # per worker; fixed so that results do not depend on the number of workers
    env_kwargs: dict = field(default_factory=dict)
    progress: bool = True
    engine: str = "local"  # local worker processes | ray actors (one machine or a cluster)
    ray_address: str | None = None  # engine=ray: a running cluster's head "HOST:PORT"; None starts a local Ray


@dataclass
class EpisodeResult:
    task: str
    index: int
    seed: int
    success: bool
    keyframes: int
    variation: int = -1
    instruction: str = ""
    error: str | None = None  # "crash: ...", "timeout", or an exception message
    seconds: float = 0.0


def run_episode(env, policy, task: str, index: int, seed: int, max_keyframes: int,
                episode_hook: Callable | None = None) -> EpisodeResult:
    """One seeded episode with ``env.rollout``; an exception is reported in the result, never raised."""
    from ..registry import task_id

    t0 = time.perf_counter()
    try:
        td = env.reset(TensorDict({K.TASK_ID: torch.tensor([task_id(task)]),
                                   K.EPISODE_SEED: torch.tensor([seed])}, batch_size=[]))
        variation, instruction = int(td[K.VARIATION]), str(td[K.INSTRUCTION])
        with torch.no_grad():
            rollout = env.rollout(max_keyframes, policy, auto_reset=False, tensordict=td,
                                  break_when_any_done=True)
        success = bool(rollout["next", K.SUCCESS].any())
        res = EpisodeResult(task, index, seed, success, int(rollout.batch_size[0]), variation, instruction,
                            seconds=time.perf_counter() - t0)
        if episode_hook is not None:
            episode_hook(res, rollout)
    except Exception as err:  # noqa: BLE001 - a failing episode must not stop the evaluation
        res = EpisodeResult(task, index, seed, False, 0, error=f"exception: {err!r}",
                            seconds=time.perf_counter() - t0)
    return res


def episode_jobs(cfg: EvalConfig) -> list[tuple[str, int, int]]:
    """Every (task, episode index, scene seed) of an evaluation, in report order."""
    return [(t, i, s) for t in cfg.tasks for i, s in enumerate(episode_seeds(cfg.seed, t, cfg.episodes_per_task))]


def summarize(cfg: EvalConfig, episodes: list[EpisodeResult], t_start: float, t_ready: float | None,
              t_end: float, restarts: int) -> dict:
    """The evaluation report (the same for every engine)."""
    per_task = {}
    for t in cfg.tasks:
        rs = [r for r in episodes if r.task == t]
        per_task[t] = {
            "success_rate": sum(r.success for r in rs) / max(len(rs), 1),
            "episodes": len(rs),
            "mean_keyframes": sum(r.keyframes for r in rs) / max(len(rs), 1),
        }
    steady = t_end - (t_ready if t_ready is not None else t_start)
    return {
        "seed": cfg.seed,
        "engine": cfg.engine,
        "tasks": per_task,
        "mean_success": sum(v["success_rate"] for v in per_task.values()) / max(len(per_task), 1),
        "episodes_per_second": len(episodes) / max(steady, 1e-9),
        "seconds": t_end - t_start,
        "workers": cfg.workers,
        "worker_restarts": restarts,
        "failed_by_error": [r.__dict__ for r in episodes if r.error],
        "episodes": [r.__dict__ for r in episodes],
    }


class EvaluationRun:
    """Evaluation as a use of the rollout engine: a fixed list of seeded episodes, one outcome each. An episode
    whose worker dies or hangs counts as a failure with the reason; it is not run again (the policy may be what
    crashes)."""

    desc = "eval episodes"

    def __init__(self, cfg: EvalConfig):
        self.cfg = cfg
        self.jobs = episode_jobs(cfg)
        self.order = {job: j for j, job in enumerate(self.jobs)}
        self.todo = list(reversed(self.jobs))
        self.done: dict[int, EpisodeResult] = {}

    def totals(self) -> dict[str, int]:
        return {"episodes": len(self.jobs)}

    def next_job(self):
        return self.todo.pop() if self.todo else None

    def finish(self, job, result: EpisodeResult) -> bool:
        self.done[self.order[job]] = result
        return True

    def lost(self, job, reason: str) -> bool:
        self.done[self.order[job]] = EpisodeResult(*job, False, 0, error=reason)
        return False

    def requeue(self, jobs) -> None:
        self.todo.extend(reversed(list(jobs)))

    def episodes(self) -> list[EpisodeResult]:
        return [self.done[j] for j in range(len(self.jobs))]


def evaluate_policy(policy_factory: Callable[[], object], cfg: EvalConfig,
                    episode_hook: Callable | None = None) -> dict:
    """Evaluate on every (task, episode) pair; returns per-task rates, per-episode outcomes and throughput.

    ``episode_hook(result, rollout)`` runs inside the worker after each episode (e.g. rerun logging); it must be
    picklable.
    """
    if cfg.workers < 1 or cfg.episodes_per_task < 0:
        raise ValueError(f"workers must be >= 1 and episodes_per_task >= 0, got {cfg.workers}, {cfg.episodes_per_task}")
    # one episode queued per worker: a worker takes the next episode when it is free, so no worker idles at the end
    # while another still has a queue (episodes take seconds; the driver's round trip between two is milliseconds)
    engine = EngineConfig(engine=cfg.engine, workers=cfg.workers, ray_address=cfg.ray_address, depth=1,
                          job_timeout=cfg.episode_timeout, progress=cfg.progress)
    run = EvaluationRun(cfg)
    t_start = time.perf_counter()
    spec = WorkerSpec(tuple(cfg.tasks), {**cfg.env_kwargs, "max_keyframes": cfg.max_keyframes}, policy_factory,
                      functools.partial(run_episode, max_keyframes=cfg.max_keyframes, episode_hook=episode_hook),
                      threads=cfg.torch_threads)
    stats = run_rollouts(spec, run, engine) if run.jobs else None
    t_end = time.perf_counter()
    t_ready = t_start + stats.all_ready_s if stats is not None and stats.all_ready_s is not None else None
    return summarize(cfg, run.episodes(), t_start, t_ready, t_end, stats.restarts if stats else 0)
