"""The rollout engine's driver over a scripted in-process pool: queueing depth, the crash and hang rules, requeued
jobs, and a worker that cannot start. (The real pools run in test_evaluation, test_dataset and test_ray_pool.)"""

import time

import pytest
from nsactor.envs.data.rollout import EngineConfig, run_rollouts


class ScriptedPool:
    """A pool whose workers finish one job per poll, die on the jobs in ``crash_on`` and never finish the jobs in
    ``hang_on``; records what each worker was given."""

    def __init__(self, crash_on=(), hang_on=(), fail_start=False):
        self.crash_on, self.hang_on, self.fail_start = set(crash_on), set(hang_on), fail_start
        self.given: list[tuple[int, tuple]] = []
        self.queued: dict[int, list] = {}
        self.started: dict[int, float] = {}
        self.replaced = 0

    def start(self, spec, workers):
        self.queued = {w: [] for w in range(workers)}
        self.fresh = set(range(workers))

    def submit(self, w, job_id, job):
        self.given.append((w, job))
        self.queued[w].append((job_id, job))

    def poll(self, timeout):
        events = []
        for w in sorted(self.fresh):
            events.append(("died", w, "crash (exit code 1)") if self.fail_start else ("ready", w))
        self.fresh = set()
        if self.fail_start:
            return events
        for w, q in self.queued.items():
            if not q:
                continue
            job_id, job = q[0]
            if job[1] in self.crash_on:
                self.crash_on.discard(job[1])  # a new worker runs the same job fine
                events.append(("died", w, "crash (exit code 3)"))
            elif job[1] in self.hang_on:
                self.started.setdefault(w, time.time())
            else:
                q.pop(0)
                events.append(("done", w, job_id, f"result {job[1]}"))
        return events

    def running(self, w):
        q = self.queued[w]
        return (q[0][0], self.started.get(w, time.time())) if q else None

    def replace(self, w):
        self.queued[w] = []
        self.started.pop(w, None)
        self.replaced += 1
        self.fresh.add(w)

    def close(self):
        pass


class ListUse:
    desc = "jobs"

    def __init__(self, n, redo_lost):
        self.todo = [("task", i, 100 + i) for i in range(n)][::-1]
        self.results, self.lost_jobs, self.requeued = {}, [], []
        self.redo_lost = redo_lost

    def totals(self):
        return {"task": len(self.todo)}

    def next_job(self):
        return self.todo.pop() if self.todo else None

    def finish(self, job, result):
        self.results[job[1]] = result
        return True

    def lost(self, job, reason):
        self.lost_jobs.append((job[1], reason))
        return self.redo_lost

    def requeue(self, jobs):
        self.requeued += [j[1] for j in jobs]
        self.todo.extend(reversed(list(jobs)))


def _run(pool, use, workers=2, **kw):
    return run_rollouts(None, use, EngineConfig(workers=workers, progress=False, **kw), pool=pool)


def test_every_job_runs_once_with_depth_jobs_queued_per_worker():
    pool, use = ScriptedPool(), ListUse(7, redo_lost=True)
    stats = _run(pool, use)
    assert use.results == {i: f"result {i}" for i in range(7)}
    assert [j[1] for _, j in pool.given[:4]] == [0, 1, 2, 3]  # two jobs for each of the two workers up front
    assert [w for w, _ in pool.given[:4]] == [0, 0, 1, 1]
    assert stats.restarts == 0 and stats.all_ready_s is not None


def test_a_crash_loses_the_running_job_and_requeues_the_queued_one():
    # evaluation's rule: the running job is counted (not run again), the job queued behind it runs elsewhere
    pool, use = ScriptedPool(crash_on={0}), ListUse(4, redo_lost=False)
    stats = _run(pool, use)
    assert use.lost_jobs == [(0, "crash (exit code 3)")]
    assert use.requeued == [1]
    assert sorted(use.results) == [1, 2, 3] and stats.restarts == 1 and pool.replaced == 1
    # collection's rule: both are run again, the lost one first
    pool, use = ScriptedPool(crash_on={0}), ListUse(4, redo_lost=True)
    _run(pool, use)
    assert use.requeued == [0, 1]
    assert sorted(use.results) == [0, 1, 2, 3]


def test_a_hung_job_is_lost_as_a_timeout():
    pool, use = ScriptedPool(hang_on={2}), ListUse(4, redo_lost=False)
    stats = _run(pool, use, job_timeout=0.05)
    assert use.lost_jobs == [(2, "timeout")]
    assert sorted(use.results) == [0, 1, 3] and stats.restarts == 1


def test_a_worker_that_cannot_start_stops_the_run():
    with pytest.raises(RuntimeError, match="could not start"):
        _run(ScriptedPool(fail_start=True), ListUse(2, redo_lost=True))


def test_bad_engine_settings_are_refused():
    with pytest.raises(ValueError, match="local, ray"):
        EngineConfig(engine="dask")
    with pytest.raises(ValueError, match="workers"):
        EngineConfig(workers=0)
