"""The Ray pool of the rollout engine: env workers as Ray actors, on one machine or a cluster.

``engine=ray`` with ``ray.address`` unset starts a local Ray instance; with ``ray.address=HOST:PORT`` it joins a
running cluster (``ray start --head --port=PORT`` on one machine, ``ray start --address=HOST:PORT`` on the others;
every node needs this package installed). Each actor builds one :class:`~nsactor.envs.data.rollout.RolloutWorker`
(a ``MultiTaskEnv`` and its own policy) and runs whole jobs: one seeded demo, or one seeded evaluation episode. The
driver, its queueing and its crash rules are ``rollout.run_rollouts``, shared with the local pool.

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

import ray
from ray.exceptions import RayActorError, RayTaskError

from .workers import Event, Job, WorkerSpec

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


@ray.remote
class RolloutActor:
    """A Ray actor holding one rollout worker (env + policy); runs one job per call, in submission order."""

    def __init__(self, spec: WorkerSpec):
        self.worker = spec.build()

    def ready(self) -> int:
        return os.getpid()

    def run(self, job: Job):
        return self.worker(job)


class RayPool:
    """``rollout.WorkerPool`` over Ray actors. Rows and outcomes come back through Ray's object store, so workers on
    other machines need no shared file system."""

    def __init__(self, address: str | None = None):
        self.address = address

    def start(self, spec: WorkerSpec, workers: int) -> None:
        connect(self.address, num_cpus=None if self.address else workers)
        self.spec_ref = ray.put(spec)  # one copy in the object store (a policy's checkpoint bytes travel once)
        self.actors: list = [None] * workers
        self.queued: list[list] = [[] for _ in range(workers)]  # per worker: [job id, future], in order
        self.head_since = [0.0] * workers  # when the oldest queued job of each worker started
        self.owner: dict = {}  # future -> worker
        self.pending_ready: dict = {}  # ready() future -> worker
        for w in range(workers):
            self._spawn(w)

    def _spawn(self, w: int) -> None:
        actor = RolloutActor.options(**ACTOR_OPTIONS).remote(self.spec_ref)
        self.actors[w] = actor
        self.pending_ready[actor.ready.remote()] = w

    def submit(self, w: int, job_id: int, job: Job) -> None:
        fut = self.actors[w].run.remote(job)
        if not self.queued[w]:
            self.head_since[w] = time.time()
        self.queued[w].append([job_id, fut])
        self.owner[fut] = w

    def _forget(self, w: int) -> None:
        """Stop waiting on a dead worker's calls (they all fail); its queue still says which job it was running."""
        for _, fut in self.queued[w]:
            self.owner.pop(fut, None)
        for fut, v in list(self.pending_ready.items()):
            if v == w:
                del self.pending_ready[fut]

    def _actor_error(self, w: int, err: RayActorError) -> Event:
        if err.actor_init_failed:  # an exception in the worker's constructor: no point in starting it again
            return ("error", w, str(err))
        code = getattr(err, "exit_code", None) or "?"
        return ("died", w, f"crash (ray actor died, exit code {code})")

    def poll(self, timeout: float) -> list[Event]:
        events: list[Event] = []
        if self.pending_ready:
            started, _ = ray.wait(list(self.pending_ready), num_returns=len(self.pending_ready), timeout=0)
            for fut in started:
                w = self.pending_ready.pop(fut)
                try:
                    ray.get(fut)
                    events.append(("ready", w))
                except RayActorError as err:
                    self._forget(w)
                    events.append(self._actor_error(w, err))
        futures = list(self.owner)
        if not futures:
            time.sleep(min(timeout, 0.05) if events else timeout)
            return events
        done, rest = ray.wait(futures, num_returns=1, timeout=timeout)
        if done and rest:
            more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
            done += more
        # an actor runs its calls in order, so results are handled oldest first per worker
        for fut in sorted(done, key=lambda f: next(i for i, (_, g) in enumerate(self.queued[self.owner[f]])
                                                   if g == f)):
            w = self.owner.get(fut)
            if w is None:  # the worker died in this batch and its other futures were dropped
                continue
            job_id = next(j for j, g in self.queued[w] if g == fut)
            try:
                result = ray.get(fut)
            except RayActorError as err:
                # the actor may have come up and died on its first job within this poll: say it was up first,
                # else the driver takes the death for a failed start
                for ready_fut in [f for f, v in self.pending_ready.items() if v == w]:
                    if ray.wait([ready_fut], timeout=0)[0]:
                        try:
                            ray.get(ready_fut)
                            events.append(("ready", w))
                        except RayActorError:
                            pass
                events.append(self._actor_error(w, err))
                self._forget(w)
                continue
            except RayTaskError as err:
                events.append(("error", w, str(err)))
                continue
            self.queued[w] = [q for q in self.queued[w] if q[1] != fut]
            del self.owner[fut]
            self.head_since[w] = time.time()
            events.append(("done", w, job_id, result))
        return events

    def running(self, w: int) -> tuple[int, float] | None:
        return (self.queued[w][0][0], self.head_since[w]) if self.queued[w] else None

    def replace(self, w: int) -> None:
        # the driver reads which job was running (``running``) before it replaces the worker
        ray.kill(self.actors[w])
        self._forget(w)
        self.queued[w] = []
        self._spawn(w)

    def close(self) -> None:
        for actor in self.actors:
            if actor is not None:
                ray.kill(actor)
