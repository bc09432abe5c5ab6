"""The rollout engine: seeded jobs ``(task, index, seed)`` run by env workers, on local processes or Ray actors.

Demo collection (the expert acts, rows are kept), evaluation (the policy acts, outcomes are kept) and expert-labelled
policy rollouts are *uses* of one engine:

- a :class:`WorkerSpec` says what a worker holds (a :class:`~nsactor.envs.multitask.MultiTaskEnv` over the tasks, a
  policy from a picklable factory) and what it runs per job (``episode_fn(env, policy, task, index, seed)``);
- a *pool* (:class:`LocalPool` here, ``RayPool`` in ``ray_pool.py``) starts the workers, hands them jobs, reports
  what they send back, tells which job a worker is running, replaces a dead worker and closes; that is all the
  per-engine code;
- :func:`run_rollouts` is the one driver: it queues ``depth`` jobs per worker (so a worker starts its next job while
  the driver handles the last result), shows the progress bars, and applies the crash rules the same way for both
  pools. A worker that dies or runs past ``job_timeout`` on a job is replaced; the job it was running goes to the
  use's ``lost`` (collection runs it again; evaluation counts the episode as failed), the jobs queued behind it are
  handed out again. An exception raised inside a worker, or a worker that cannot start, stops the run with the
  worker's traceback.

A job's outcome depends only on the job (the scene of ``seed``, a fixed torch thread count per worker), not on which
worker runs it or when, so results are the same for any number of workers and either pool.
"""

from __future__ import annotations

import queue
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from .workers import Event, Job, WorkerSpec

ENGINES = ("local", "ray")


def check_engine(engine: str) -> str:
    """``engine`` of collection and evaluation: local worker processes or Ray actors."""
    if engine not in ENGINES:
        raise ValueError(f"engine={engine!r} is not supported; use one of {', '.join(ENGINES)} "
                         f"(ray needs the optional extra: pip install -e '.[ray]')")
    return engine


@dataclass(frozen=True)
class EngineConfig:
    engine: str = "local"  # local: worker processes on this machine | ray: Ray actors (one machine or a cluster)
    workers: int = 2
    ray_address: str | None = None  # engine=ray: a running cluster's head "HOST:PORT"; None starts a local Ray
    depth: int = 2  # jobs queued per worker: it starts the next one while the driver handles the last result
    job_timeout: float | None = None  # s of wall time on one job before its worker counts as hung (None: never)
    progress: bool = True

    def __post_init__(self):
        check_engine(self.engine)
        if self.workers < 1 or self.depth < 1:
            raise ValueError(f"workers and depth must be >= 1, got workers={self.workers}, depth={self.depth}")


# --------------------------------------------------------------------------------------------
# pools: the per-engine part
# --------------------------------------------------------------------------------------------
class WorkerPool(Protocol):
    def start(self, spec: WorkerSpec, workers: int) -> None: ...

    def submit(self, w: int, job_id: int, job: Job) -> None: ...

    def poll(self, timeout: float) -> list[Event]: ...

    def running(self, w: int) -> tuple[int, float] | None:
        """The job id worker ``w`` is running and since when (``time.time()``), or None when it is idle."""

    def replace(self, w: int) -> None:
        """Kill worker ``w`` (if alive) and start a new one in its slot; its queued jobs are dropped."""

    def close(self) -> None: ...


def _die_with_parent() -> None:
    """Linux: the kernel kills this worker when the driver dies (even by SIGKILL), so a killed run leaves no
    orphaned env workers behind."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _share(result):
    """Every TensorDict of a result in one shared-memory block: the queue then passes one file descriptor per
    TensorDict instead of one per field (about 25 for a demo)."""
    if isinstance(result, TensorDictBase):
        return result.consolidate(share_memory=True)
    if isinstance(result, tuple):
        return tuple(_share(r) for r in result)
    return result


def _local_worker(w: int, spec: WorkerSpec, jobs, results, current) -> None:
    _die_with_parent()
    try:
        worker = spec.build()
    except Exception:  # noqa: BLE001 - reported to the driver, which fails loudly
        import traceback

        results.put(("error", w, traceback.format_exc()))
        return
    results.put(("ready", w))
    try:
        while (item := jobs.get()) is not None:
            job_id, job = item
            # Shared memory, not the queue, says what runs: a message queued just before a crash can be lost.
            current[2 * w + 1] = time.time()
            current[2 * w] = job_id
            results.put(("done", w, job_id, _share(worker(job))))
            current[2 * w] = -1
        worker.close()
    except Exception:  # noqa: BLE001
        import traceback

        results.put(("error", w, traceback.format_exc()))


class LocalPool:
    """Worker processes on this machine (spawned, one job queue each, one shared result queue)."""

    def __init__(self):
        self.ctx = torch.multiprocessing.get_context("spawn")
        self.results = self.ctx.Queue()
        self.reported: set[int] = set()  # dead workers already reported

    def start(self, spec: WorkerSpec, workers: int) -> None:
        self.spec = spec
        self.current = self.ctx.Array("d", [-1.0, 0.0] * workers, lock=False)  # per worker: job id, start time
        self.procs, self.queues = [None] * workers, [None] * workers
        for w in range(workers):
            self._spawn(w)

    def _spawn(self, w: int) -> None:
        jobs = self.ctx.Queue()
        proc = self.ctx.Process(target=_local_worker, args=(w, self.spec, jobs, self.results, self.current),
                                daemon=True)
        proc.start()
        self.procs[w], self.queues[w] = proc, jobs
        self.reported.discard(w)

    def submit(self, w: int, job_id: int, job: Job) -> None:
        self.queues[w].put((job_id, job))

    def poll(self, timeout: float) -> list[Event]:
        events = []
        try:
            events.append(self.results.get(timeout=timeout))
            while True:
                events.append(self.results.get_nowait())
        except queue.Empty:
            pass
        for w, proc in enumerate(self.procs):
            if w not in self.reported and not proc.is_alive():
                try:  # whatever it sent before dying comes first
                    while True:
                        events.append(self.results.get_nowait())
                except queue.Empty:
                    pass
                self.reported.add(w)
                events.append(("died", w, f"crash (exit code {proc.exitcode})"))
        return events

    def running(self, w: int) -> tuple[int, float] | None:
        job_id = int(self.current[2 * w])
        return (job_id, self.current[2 * w + 1]) if job_id >= 0 else None

    def replace(self, w: int) -> None:
        proc = self.procs[w]
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=10)
        self.current[2 * w] = -1
        self._spawn(w)

    def close(self) -> None:
        for jobs in self.queues:
            jobs.put(None)
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()


def make_pool(cfg: EngineConfig) -> WorkerPool:
    if cfg.engine == "ray":
        from .ray_pool import RayPool

        return RayPool(cfg.ray_address)
    return LocalPool()


# --------------------------------------------------------------------------------------------
# the driver
# --------------------------------------------------------------------------------------------
class RolloutUse(Protocol):
    """What a use of the engine decides: the jobs, what a result means, and what a lost job means."""

    desc: str  # progress bar label

    def totals(self) -> dict[str, int]:
        """Jobs each task still has to finish (the progress bars)."""

    def next_job(self) -> Job | None:
        """The next job to hand out, or None for now (jobs may come back through ``requeue``)."""

    def finish(self, job: Job, result) -> bool:
        """A job's result; returns whether it counts as one finished job on the bars."""

    def lost(self, job: Job, reason: str) -> bool:
        """The worker died or hung while running ``job`` (``reason``); True: run it again, False: it is done."""

    def requeue(self, jobs: Sequence[Job]) -> None:
        """Jobs to hand out again first, in this order (queued on a dead worker, or lost and to be redone)."""


@dataclass
class RolloutStats:
    seconds: float = 0.0  # the whole run, worker start-up included
    first_ready_s: float | None = None  # until the first worker was up
    all_ready_s: float | None = None  # until every worker was up (throughput counts from there)
    restarts: int = 0  # workers replaced after a death or a hang


def run_rollouts(spec: WorkerSpec, use: RolloutUse, cfg: EngineConfig, on_start: Callable | None = None,
                 pool: WorkerPool | None = None) -> RolloutStats:
    """Run every job of ``use`` on ``cfg.workers`` workers built from ``spec``; returns the engine's timings.

    ``on_start()`` runs in the driver once the workers are starting (e.g. work that would otherwise delay the first
    results)."""
    W = cfg.workers
    pool = pool or make_pool(cfg)
    stats = RolloutStats()
    t0 = time.perf_counter()
    held: list[deque[int]] = [deque() for _ in range(W)]  # job ids handed to each worker, in order
    jobs: dict[int, Job] = {}
    ids = iter(range(1 << 62))
    up: set[int] = set()
    totals = use.totals()
    per_task = {t: tqdm(total=n, desc=t, disable=not cfg.progress or len(totals) < 2, leave=False, position=i + 1)
                for i, (t, n) in enumerate(totals.items()) if n > 0}
    overall = tqdm(total=sum(totals.values()), desc=use.desc, disable=not cfg.progress, position=0)

    def submit(w: int) -> None:
        while len(held[w]) < cfg.depth and (job := use.next_job()) is not None:
            job_id = next(ids)
            jobs[job_id] = job
            held[w].append(job_id)
            pool.submit(w, job_id, job)

    def count(task: str) -> None:
        overall.update(1)
        if task in per_task:
            per_task[task].update(1)

    def lose(w: int, reason: str) -> None:
        if w not in up:
            raise RuntimeError(f"{use.desc} worker {w} could not start: {reason}")
        running = pool.running(w)
        lost = [jobs.pop(j) for j in held[w]]
        was_running = [running is not None and j == running[0] for j in held[w]]
        held[w].clear()
        up.discard(w)
        pool.replace(w)
        stats.restarts += 1
        again = []
        for job, run in zip(lost, was_running, strict=True):
            if not run or use.lost(job, reason):
                again.append(job)
            else:
                count(job[0])
        use.requeue(again)

    pool.start(spec, W)
    try:
        if on_start is not None:
            on_start()
        for w in range(W):
            submit(w)
        while any(held):
            for event in pool.poll(1.0):
                kind, w = event[0], event[1]
                if kind == "ready":
                    up.add(w)
                    now = time.perf_counter() - t0
                    stats.first_ready_s = stats.first_ready_s if stats.first_ready_s is not None else now
                    if len(up) == W and stats.all_ready_s is None:
                        stats.all_ready_s = now
                elif kind == "done":
                    up.add(w)  # a Ray worker's first result can arrive before its "ready"
                    job_id, result = event[2], event[3]
                    if job_id in held[w]:  # else: a stale result of a worker replaced meanwhile
                        held[w].remove(job_id)
                        job = jobs.pop(job_id)
                        if use.finish(job, result):
                            count(job[0])
                    del result, event  # a demo's shared memory is released once the use has stored it
                elif kind == "error":
                    raise RuntimeError(f"{use.desc} worker {w} failed:\n{event[2]}")
                elif kind == "died":
                    lose(w, event[2])
            if cfg.job_timeout is not None:
                now = time.time()
                for w in range(W):
                    running = pool.running(w)
                    if running is not None and running[0] in held[w] and now - running[1] > cfg.job_timeout:
                        lose(w, "timeout")
            for w in range(W):
                submit(w)
    finally:
        pool.close()
        for bar in per_task.values():
            bar.close()
        overall.close()
    stats.seconds = time.perf_counter() - t0
    return stats
