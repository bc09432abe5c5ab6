"""Parallel, crash-tolerant evaluation of any TorchRL policy on fixed, seeded episodes.

Each worker process holds a :class:`~nsactor.envs.multitask.MultiTaskEnv` and its own copy of the policy (built by
a picklable ``policy_factory``) and runs whole episodes with TorchRL's ``env.rollout`` (at most
``max_keyframes`` steps, stopping at success). Episode ``i`` of task ``t`` always gets the scene of
``episode_seeds(seed, t, n)[i]``, whichever worker runs it, and every worker uses the same number of torch threads,
so outcomes do not depend on the number of workers.

A worker that crashes or exceeds ``episode_timeout`` seconds on one episode is killed and restarted; that episode is
counted as a failure and reported (``"error"`` field), and the evaluation still finishes.

``engine="ray"`` runs the same :func:`run_episode` in Ray actors (``ray_engine.py``), on this machine or a cluster.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict

from . import keys as K
from .seeding import episode_seeds
from .utils import check_engine, limit_worker_threads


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


def make_worker_state(policy_factory, tasks, env_kwargs, max_keyframes, threads):
    """The policy and the env one evaluation worker holds (a local process or a Ray actor)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    limit_worker_threads(threads)
    from .multitask import MultiTaskEnv

    policy = policy_factory()
    env = MultiTaskEnv(list(tasks), **{**env_kwargs, "max_keyframes": max_keyframes})
    return policy, env


def run_episode(env, policy, task: str, index: int, seed: int, max_keyframes: int,
                episode_hook: Callable | None = None) -> EpisodeResult:
    """One seeded episode with ``env.rollout``; an exception is reported in the result, never raised."""
    from .registry import task_id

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


def _worker(worker_id: int, jobs, results, current, policy_factory, tasks, env_kwargs, max_keyframes, threads,
            episode_hook):
    try:
        policy, env = make_worker_state(policy_factory, tasks, env_kwargs, max_keyframes, threads)
    except Exception:  # noqa: BLE001 - reported to the parent, which then fails loudly
        results.put(("fatal", worker_id, None, traceback.format_exc()))
        return
    results.put(("ready", worker_id, None, None))
    while True:
        job = jobs.get()
        if job is None:
            break
        job_id, task, index, seed = job
        # Shared memory, not the queue: a message queued just before a crash can be lost with the process.
        current[2 * worker_id + 1] = time.time()
        current[2 * worker_id] = job_id
        res = run_episode(env, policy, task, index, seed, max_keyframes, episode_hook)
        results.put(("done", worker_id, job_id, res))
        current[2 * worker_id] = -1
    env.close()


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


def evaluate_policy(policy_factory: Callable[[], object], cfg: EvalConfig,
                    episode_hook: Callable | None = None) -> dict:
    """Evaluate on every (task, episode) pair; returns per-task rates, per-episode outcomes and throughput.

    ``episode_hook(result, rollout)`` runs inside the worker after each episode (e.g. rerun logging); it must be
    picklable.
    """
    if cfg.workers < 1 or cfg.episodes_per_task < 0:
        raise ValueError(f"workers must be >= 1 and episodes_per_task >= 0, got {cfg.workers}, {cfg.episodes_per_task}")
    check_engine(cfg.engine)
    if cfg.engine == "ray":
        from .ray_engine import evaluate_policy_ray

        return evaluate_policy_ray(policy_factory, cfg, episode_hook)
    ctx = mp.get_context("spawn")
    job_list = episode_jobs(cfg)
    jobs, results = ctx.Queue(), ctx.Queue()
    current = ctx.Array("d", [-1.0, 0.0] * cfg.workers, lock=False)  # per worker: running job id, start time
    for j, job in enumerate(job_list):
        jobs.put((j, *job))
    args = (jobs, results, current, policy_factory, tuple(cfg.tasks), cfg.env_kwargs, cfg.max_keyframes,
            cfg.torch_threads, episode_hook)

    def spawn(w):
        p = ctx.Process(target=_worker, args=(w, *args), daemon=True)
        p.start()
        return p

    t_start = time.perf_counter()
    procs = {w: spawn(w) for w in range(cfg.workers)}
    running: dict[int, tuple[int, float]] = {}  # worker -> (job id, start time), from the shared array
    done: dict[int, EpisodeResult] = {}
    restarts = 0
    t_ready = None
    ready = 0
    up: set[int] = set()  # workers that finished starting since their last (re)spawn
    last_progress = time.time()
    from tqdm import tqdm

    bar = tqdm(total=len(job_list), desc="eval episodes", disable=not cfg.progress)
    try:
        while len(done) < len(job_list):
            try:
                kind, w, job_id, payload = results.get(timeout=1.0)
                if kind == "fatal":
                    raise RuntimeError(f"evaluation worker {w} could not start:\n{payload}")
                if kind == "ready":
                    ready += 1
                    up.add(w)
                    if ready == cfg.workers and t_ready is None:  # throughput counts once all workers are up
                        t_ready = time.perf_counter()
                elif kind == "done":
                    if job_id not in done:
                        done[job_id] = payload
                        bar.update(1)
                        last_progress = time.time()
            except queue.Empty:
                pass
            running = {w: (int(current[2 * w]), current[2 * w + 1]) for w in procs if current[2 * w] >= 0}
            running = {w: j for w, j in running.items() if j[0] not in done}
            idle = not running and len(up) == len(procs)
            if idle and time.time() - last_progress > cfg.episode_timeout:
                # every worker is up and idle, yet episodes are missing: a worker died between taking a job and
                # reporting it; count what is left as lost rather than waiting forever
                for j in range(len(job_list)):
                    if j not in done:
                        done[j] = EpisodeResult(*job_list[j], False, 0, error="lost (worker died before starting it)")
                break
            for w, p in list(procs.items()):
                job = running.get(w)
                hung = job is not None and time.time() - job[1] > cfg.episode_timeout
                if p.is_alive() and not hung:
                    continue
                if hung:
                    p.kill()
                p.join(timeout=10)
                if job is not None and job[0] not in done:
                    t, i, s = job_list[job[0]]
                    reason = "timeout" if hung else f"crash (exit code {p.exitcode})"
                    done[job[0]] = EpisodeResult(t, i, s, False, 0, error=reason)
                    bar.update(1)
                current[2 * w] = -1
                up.discard(w)
                if len(done) < len(job_list):
                    procs[w] = spawn(w)
                    restarts += 1
                    last_progress = time.time()
    finally:
        for _ in procs:
            jobs.put(None)
        for p in procs.values():
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
        bar.close()
    t_end = time.perf_counter()
    episodes = [done[j] for j in range(len(job_list))]
    return summarize(cfg, episodes, t_start, t_ready, t_end, restarts)
