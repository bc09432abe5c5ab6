"""The Ray engine of demo collection and evaluation: env workers as Ray actors, on one machine or a cluster.

``engine=ray`` with ``ray.address`` unset starts a local Ray instance; with ``ray.address=HOST:PORT`` it joins a
running cluster (``ray start --head --port=PORT`` on one machine, ``ray start --address=HOST:PORT`` on the others;
every node needs this package installed). Each actor holds one :class:`~nsactor.envs.multitask.MultiTaskEnv` (and,
for evaluation, its own policy) and runs whole jobs: one seeded expert demo, or one seeded evaluation episode.

Why actors and not ``torchrl.collectors.distributed.RayCollector``: a collector hands out batches of frames from
whatever episodes its workers happen to be in, with policy-weight syncing for on-policy RL. Our jobs are whole,
seeded episodes: demo ``i`` of task ``t`` must be the scene of ``episode_seeds(seed, t, n)[i]`` and is committed
atomically once complete; evaluation episode ``i`` must be the same scene whatever worker runs it. An actor per
worker that runs one job per call gives exactly that, and a dead actor maps to exactly one lost job, which is redone
(collection) or counted as a crashed episode (evaluation), as with the local engine.

The driver (this process) alone writes the dataset and the report, so the workers need no shared file system:
rows come back through Ray's object store and a checkpoint's bytes travel to the actors the same way.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable

import ray
import torch
from ray.exceptions import RayActorError, RayTaskError
from tqdm import tqdm

from .collection import CollectionConfig, CollectionRun, env_kwargs_of, record_demo
from .evaluation import EpisodeResult, EvalConfig, episode_jobs, make_worker_state, run_episode, summarize
from .utils import limit_worker_threads

CONNECT_TIMEOUT_S = 30.0  # reaching the head's port; the whole refusal stays well within 60 s


def _split(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"ray.address={address!r} is not HOST:PORT (e.g. 127.0.0.1:6379, the address "
                         f"`ray start --head --port=6379` prints), 'auto', or null for a local Ray instance")
    return host, int(port)


def _probe(address: str, timeout: float) -> None:
    """Fail fast (and name the address) when nothing listens at ``HOST:PORT``: ``ray.init`` itself retries for
    minutes before giving up."""
    host, port = _split(address)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as err:
        raise ConnectionError(f"ray.address={address!r}: no Ray head answers there ({err}); start one with "
                              f"`ray start --head --port={port}` on {host}, or leave ray.address unset to run a "
                              f"local Ray instance") from err


def connect(address: str | None = None, num_cpus: int | None = None) -> None:
    """Join the Ray cluster at ``address``, or start a local instance; a no-op if this process is connected."""
    if address and address not in ("auto", "local"):
        _split(address)
    if ray.is_initialized():
        return
    kwargs = dict(include_dashboard=False, log_to_driver=True, configure_logging=False)
    if address and address != "local":
        if address != "auto":
            _probe(address, CONNECT_TIMEOUT_S)
        ray.init(address=address, **kwargs)
    else:
        # workers are env processes that set their own thread counts; one CPU each is what they use
        ray.init(num_cpus=num_cpus, **kwargs)


ACTOR_OPTIONS = dict(num_cpus=1, max_restarts=0)  # a dead actor is replaced by the driver, which knows its job


# --------------------------------------------------------------------------------------------
# collection
# --------------------------------------------------------------------------------------------
@ray.remote
class DemoWorker:
    """A Ray actor with one ``MultiTaskEnv`` that records whole expert demos."""

    def __init__(self, tasks: list[str], env_kwargs: dict, spec):
        from .experts import ExpertPolicy
        from .multitask import MultiTaskEnv

        limit_worker_threads(1)
        self.env = MultiTaskEnv(list(tasks), **env_kwargs)
        self.policy = ExpertPolicy()
        self.spec = spec

    def ready(self) -> int:
        return os.getpid()

    def run(self, task: str, seed: int):
        with torch.no_grad():
            return record_demo(self.env, self.policy, task, seed, self.spec)


def collect_demos_ray(cfg: CollectionConfig) -> dict:
    """``collect_demos`` with ``cfg.workers`` Ray actors (same dataset, same commit/resume/integrity rules)."""
    run = CollectionRun(cfg)
    if run.total == 0:
        return run.close()
    connect(cfg.ray_address, num_cpus=None if cfg.ray_address else cfg.workers)
    spec_ref = ray.put(run.spec)
    env_kwargs = env_kwargs_of(cfg)

    def spawn():
        return DemoWorker.options(**ACTOR_OPTIONS).remote(list(cfg.tasks), env_kwargs, spec_ref)

    actors = [spawn() for _ in range(cfg.workers)]
    run.prepare()
    inflight: dict = {}  # future -> (worker slot, job)
    # two jobs queued per actor, so it starts the next demo while the driver commits the last one
    depth = 2

    def submit(w: int) -> bool:
        job = run.next_job()
        if job is None:
            return False
        inflight[actors[w].run.remote(job[0], job[2])] = (w, job)
        return True

    with run:
        try:
            for w in range(cfg.workers):
                for _ in range(depth):
                    submit(w)
            ready = [a.ready.remote() for a in actors]
            while inflight:
                if ready:
                    started, ready = ray.wait(ready, num_returns=len(ready), timeout=0)
                    if started:
                        run.worker_ready()
                done, _ = ray.wait(list(inflight), num_returns=1, timeout=1.0)
                for fut in done:
                    w, job = inflight.pop(fut)
                    try:
                        rows, success, variation, instruction = ray.get(fut)
                    except RayActorError:
                        # The worker died mid-demo. Nothing of its demos was committed (the driver commits only
                        # complete demos): run them again first, on a new actor.
                        queued = {f: j2 for f, (w2, j2) in inflight.items() if w2 == w}
                        for f in queued:
                            del inflight[f]
                        run.redo([job, *queued.values()])
                        actors[w] = spawn()
                        ready.append(actors[w].ready.remote())
                        for _ in range(depth):
                            submit(w)
                        continue
                    except RayTaskError as err:
                        raise RuntimeError(f"collecting {job[0]} demo {job[1]} (seed {job[2]}) failed in a Ray "
                                           f"worker:\n{err}") from err
                    run.finish(job, rows, success, variation, instruction)
                    submit(w)
        finally:
            for a in actors:
                ray.kill(a)
    return run.close()


# --------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------
@ray.remote
class EvalWorker:
    """A Ray actor with its own policy and ``MultiTaskEnv``; runs one seeded episode per call."""

    def __init__(self, policy_factory, tasks, env_kwargs, max_keyframes: int, threads: int, episode_hook):
        self.policy, self.env = make_worker_state(policy_factory, tasks, env_kwargs, max_keyframes, threads)
        self.max_keyframes, self.hook = max_keyframes, episode_hook

    def ready(self) -> int:
        return os.getpid()

    def run(self, task: str, index: int, seed: int) -> EpisodeResult:
        return run_episode(self.env, self.policy, task, index, seed, self.max_keyframes, self.hook)


def evaluate_policy_ray(policy_factory: Callable[[], object], cfg: EvalConfig,
                        episode_hook: Callable | None = None) -> dict:
    """``evaluate_policy`` on ``cfg.workers`` Ray actors: the same per-episode outcomes as the local engine.

    A worker that dies during an episode (or runs past ``episode_timeout``) is replaced by a new actor and the
    episode counts as a failure with ``error`` "crash ..." or "timeout", as in the local engine."""
    connect(cfg.ray_address, num_cpus=None if cfg.ray_address else cfg.workers)
    job_list = episode_jobs(cfg)
    args = (ray.put(policy_factory), tuple(cfg.tasks), cfg.env_kwargs, cfg.max_keyframes, cfg.torch_threads,
            episode_hook)

    def spawn():
        return EvalWorker.options(**ACTOR_OPTIONS).remote(*args)

    t_start = time.perf_counter()
    actors = [spawn() for _ in range(cfg.workers)]
    try:
        ray.get([a.ready.remote() for a in actors])
    except RayActorError as err:
        for a in actors:
            ray.kill(a)
        raise RuntimeError(f"an evaluation worker could not start:\n{err}") from err
    t_ready = time.perf_counter()
    todo = list(range(len(job_list)))[::-1]
    inflight: dict = {}  # future -> (worker slot, job id, start time)
    done: dict[int, EpisodeResult] = {}
    restarts = 0
    bar = tqdm(total=len(job_list), desc="eval episodes", disable=not cfg.progress)

    def submit(w: int) -> None:
        if todo:
            j = todo.pop()
            t, i, s = job_list[j]
            inflight[actors[w].run.remote(t, i, s)] = (w, j, time.time())

    try:
        for w in range(cfg.workers):
            submit(w)
        while inflight:
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=1.0)
            for fut in ready:
                w, j, _ = inflight.pop(fut)
                try:
                    done[j] = ray.get(fut)
                except RayActorError as err:
                    code = getattr(err, "exit_code", None) or "?"
                    done[j] = EpisodeResult(*job_list[j], False, 0, error=f"crash (ray actor died, exit code {code})")
                    actors[w] = spawn()
                    restarts += 1
                bar.update(1)
                submit(w)
            now = time.time()
            for fut, (w, j, t0) in list(inflight.items()):
                if now - t0 > cfg.episode_timeout:
                    del inflight[fut]
                    ray.kill(actors[w])
                    done[j] = EpisodeResult(*job_list[j], False, 0, error="timeout")
                    bar.update(1)
                    actors[w] = spawn()
                    restarts += 1
                    submit(w)
    finally:
        bar.close()
        for a in actors:
            ray.kill(a)
    t_end = time.perf_counter()
    return summarize(cfg, [done[j] for j in range(len(job_list))], t_start, t_ready, t_end, restarts)
