"""Parallel demo collection: the scripted expert (a TorchRL policy) runs whole demos in worker processes.

Each worker is a process with a :class:`~nsactor.envs.multitask.MultiTaskEnv` (every task, built lazily), spawned
once for the whole collection; it records one complete demo per job (:func:`record_demo`) and sends its rows back
once, in shared memory, so the driver only commits (engine ``local``; engine ``ray`` runs the same function in Ray
actors, see ``ray_engine.py``). Episode ``i`` of task ``t`` uses ``episode_seeds(seed, t, ...)[i]``; a run into an
existing folder collects only the indices that are not committed yet. Demos that do not end in success are
discarded, as RLBench does, and the next index is tried.
"""

from __future__ import annotations

import functools
import queue
import signal
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import step_mdp
from tqdm import tqdm

from . import keys as K
from .arena import STATIC_CAMERAS
from .dataset import (
    EPISODE_ID,
    INSTRUCTION_ID,
    IS_KEYFRAME,
    NERF_VALID,
    ROT_BINS,
    DatasetSpec,
    DemoWriter,
)
from .experts import ExpertPolicy
from .geometry import quat_to_discrete_euler
from .multitask import MultiTaskEnv
from .registry import task_id
from .seeding import episode_seeds
from .utils import atomic_write_json, check_engine, limit_worker_threads


@dataclass
class CollectionConfig:
    tasks: list[str]
    demos_per_task: int
    out: str
    workers: int = 2
    seed: int = 0
    cameras: tuple[str, ...] = ("front",)
    image_size: int = 128
    nerf_views: int = 19
    nerf_image_size: int = 128
    augment_every: int = 0  # PerAct demo augmentation: every n-th dense frame (PerAct: 10); 0 = off
    max_keyframes: int = 25
    max_attempts_per_demo: int = 3  # candidate seeds tried per requested demo before giving up on a task
    progress: bool = True
    engine: str = "local"  # local: worker processes on this machine | ray: Ray actors (one machine or a cluster)
    ray_address: str | None = None  # engine=ray: a running cluster's head "HOST:PORT"; None starts a local Ray


def env_kwargs_of(cfg: CollectionConfig) -> dict:
    """Keyword arguments of the ``MultiTaskEnv`` every collection worker holds."""
    return dict(cameras=tuple(cfg.cameras), image_size=cfg.image_size, nerf_views=cfg.nerf_views,
                nerf_image_size=cfg.nerf_image_size, max_keyframes=cfg.max_keyframes,
                augment_every=cfg.augment_every)


def dataset_spec_of(cfg: CollectionConfig) -> DatasetSpec:
    return DatasetSpec(tuple(cfg.cameras), cfg.image_size, cfg.nerf_views, cfg.nerf_image_size, True)


def _rows_for_step(obs: TensorDict, action: TensorDict, nxt: TensorDict, spec: DatasetSpec) -> list[TensorDict]:
    """Dataset rows produced by one env step: the keyframe row, plus demo-augmentation rows."""
    q = action[K.QUATERNION].double().numpy()
    act = {
        K.POSITION: action[K.POSITION].float(),
        K.QUATERNION: action[K.QUATERNION].float(),
        ROT_BINS: torch.from_numpy(quat_to_discrete_euler(q)),
        K.GRIPPER_OPEN: action[K.GRIPPER_OPEN].long(),
        K.IGNORE_COLLISIONS: action[K.IGNORE_COLLISIONS].long(),
    }
    base = {
        K.TASK_ID: obs[K.TASK_ID], K.VARIATION: obs[K.VARIATION], K.KEYFRAME_INDEX: obs[K.KEYFRAME_INDEX],
        K.EPISODE_SEED: obs[K.EPISODE_SEED], K.ACTION: act,
        INSTRUCTION_ID: torch.zeros(1, dtype=torch.int64), EPISODE_ID: torch.zeros(1, dtype=torch.int64),
    }

    def cams(src):
        return {c: {f: src[K.CAMERAS, c, f] for f in (K.RGB, K.DEPTH, K.INTRINSICS, K.EXTRINSICS)}
                for c in spec.cameras}

    row = TensorDict({**base, K.CAMERAS: cams(obs), K.PROPRIO: obs[K.PROPRIO], K.EE_POSE: obs[K.EE_POSE],
                      K.JOINT_POSITIONS: obs[K.JOINT_POSITIONS], IS_KEYFRAME: torch.ones(1, dtype=torch.bool),
                      NERF_VALID: torch.tensor([spec.nerf_views > 0])}, batch_size=[])
    if spec.nerf_views:
        row[K.NERF] = obs[K.NERF].clone()
    rows = [row]
    if K.AUGMENT in nxt.keys():
        aug = nxt[K.AUGMENT]
        valid = aug.get(K.AUGMENT_VALID)
        for s in range(aug.batch_size[0]):
            if not bool(valid[s]):
                continue
            frame = aug[s]
            r = TensorDict({**base, K.CAMERAS: cams(frame), K.PROPRIO: frame[K.PROPRIO], K.EE_POSE: frame[K.EE_POSE],
                            K.JOINT_POSITIONS: frame[K.JOINT_POSITIONS], IS_KEYFRAME: torch.zeros(1, dtype=torch.bool),
                            NERF_VALID: torch.zeros(1, dtype=torch.bool)}, batch_size=[])
            if spec.nerf_views:
                r[K.NERF] = torch.zeros_like(row[K.NERF])
            rows.append(r)
    return rows


_STRINGS = (K.INSTRUCTION, K.TASK, ("next", K.INSTRUCTION), ("next", K.TASK), "env_index", ("next", "env_index"))


def record_demo(env: MultiTaskEnv, policy, task: str, seed: int, spec: DatasetSpec):
    """Run the expert on one seeded scene in this process; returns ``(rows, success, variation, instruction)``.

    What every collection worker runs (local processes and Ray actors). The rows already have their stored dtypes
    (depth float16, semantics int16): workers convert, ship about half the bytes, and the driver only writes them."""
    td = env.reset(TensorDict({K.TASK_ID: torch.tensor([task_id(task)]), K.EPISODE_SEED: torch.tensor([seed])},
                              batch_size=[]))
    instruction = str(td.get_non_tensor(K.INSTRUCTION))
    obs = td.exclude(*_STRINGS)
    rows: list[TensorDict] = []
    while True:
        out = env.step(policy(obs)).exclude(*_STRINGS)
        nxt = out["next"]
        rows += _rows_for_step(out, out[K.ACTION], nxt, spec)
        if bool(nxt[K.DONE]) or not bool(nxt[K.EXPERT, K.EXPERT_VALID]):
            stored = torch.stack(rows)
            for key, leaf in spec.row_template().items(True, True):
                if key in stored.keys(True, True):
                    stored.set(key, stored.get(key).to(leaf.dtype))
            return stored, bool(nxt[K.SUCCESS]), int(out[K.VARIATION]), instruction
        obs = step_mdp(out)


def _die_with_parent() -> None:
    """Linux: the kernel kills this worker when the collecting process dies (even by SIGKILL), so a killed
    collection leaves no orphaned env workers behind."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


class CollectionRun:
    """What both engines share: the writer, the job list (task, index, seed), commits and the stats.

    A job is one requested demo index; ``finish`` commits a successful demo (one ``DemoWriter.add_demo``, atomic)
    or records the index as failed (the expert did not succeed on that scene, so the next candidate seed is tried).
    """

    def __init__(self, cfg: CollectionConfig):
        self.cfg = cfg
        self.spec = dataset_spec_of(cfg)
        # capacity estimate: keyframes (<= 12 per demo on our tasks) plus augmentation rows; grows if exceeded
        per_demo = 12 * (1 + (3 if cfg.augment_every else 0))
        collection = {
            "seed": cfg.seed, "augment_every": cfg.augment_every, "max_keyframes": cfg.max_keyframes,
            "cameras": {c.name: {"eye": c.eye, "target": c.target, "fovy": c.fovy} for c in STATIC_CAMERAS},
        }
        self.writer = DemoWriter(cfg.out, self.spec, capacity=max(1, per_demo * cfg.demos_per_task * len(cfg.tasks)),
                                 collection=collection)
        done = self.writer.committed()
        self.failed = {t: set(v) for t, v in self.writer.meta.collection.get("failed", {}).items()}
        self.jobs: deque = deque()
        self.remaining = {}
        for t in cfg.tasks:
            have = done.get(t, set())
            need = cfg.demos_per_task - len(have)
            self.remaining[t] = max(need, 0)
            if need <= 0:
                continue
            limit = cfg.demos_per_task * cfg.max_attempts_per_demo
            candidates = [i for i in range(limit) if i not in have and i not in self.failed.get(t, set())]
            seeds = episode_seeds(cfg.seed, t, limit)
            self.jobs.extend((t, i, seeds[i]) for i in candidates)
        self.total = sum(self.remaining.values())
        self.outstanding = Counter()  # jobs of each task handed to a worker and not finished
        self.stats = {"demos": 0, "workers": cfg.workers, "engine": cfg.engine, "demos_per_minute": 0.0,
                      "bytes_per_transition": self.spec.bytes_per_row(), "failed_demos": 0, "rows": 0,
                      "worker_restarts": 0}
        self.t0 = self.t_ready = time.perf_counter()
        self._ready = False
        self.bars, self.overall = {}, None

    def __enter__(self):
        self.bars = {t: tqdm(total=n, desc=t, disable=not self.cfg.progress, leave=False, position=i + 1)
                     for i, (t, n) in enumerate(self.remaining.items()) if n > 0}
        self.overall = tqdm(total=self.total, desc="demos", disable=not self.cfg.progress, position=0)
        return self

    def __exit__(self, *exc):
        for bar in self.bars.values():
            bar.close()
        if self.overall is not None:
            self.overall.close()
        return False

    def prepare(self) -> None:
        """Build the semantic label lists of the tasks still to collect (one scene build each, a few tenths of a
        second) while the workers start, instead of at each task's first commit, where the workers wait on it."""
        for t, n in self.remaining.items():
            if n > 0:
                semantic_labels(t)

    def worker_ready(self) -> None:
        if not self._ready:  # throughput counts once a worker is up
            self.t_ready, self._ready = time.perf_counter(), True

    def next_job(self):
        """The next candidate of a task that still needs more demos than are being recorded. Never more jobs of a
        task run at once than it misses, so the committed indices are the first successful candidates in order,
        however many workers there are and whichever finishes first."""
        for k, job in enumerate(self.jobs):
            t = job[0]
            if self.remaining[t] - self.outstanding[t] > 0:
                del self.jobs[k]
                self.outstanding[t] += 1
                return job
        return None

    def redo(self, jobs: list) -> None:
        """A worker died holding ``jobs``: nothing of them was committed; run them again first."""
        for t, _, _ in jobs:
            self.outstanding[t] -= 1
        self.jobs.extendleft(reversed(jobs))
        self.stats["worker_restarts"] += 1

    def finish(self, job, rows: TensorDictBase, success: bool, variation: int, instruction: str) -> None:
        t, i, s = job
        self.outstanding[t] -= 1
        if success and self.remaining[t] > 0:
            self.writer.add_demo(rows, t, i, s, variation, instruction, semantic_labels(t))
            self.remaining[t] -= 1
            self.stats["demos"] += 1
            self.stats["rows"] += len(rows)
            self.bars[t].update(1)
            self.overall.update(1)
        elif not success:
            self.failed.setdefault(t, set()).add(i)
            self.writer.meta.collection["failed"] = {k: sorted(v) for k, v in self.failed.items()}
            self.stats["failed_demos"] += 1

    def close(self) -> dict:
        if any(n > 0 for n in self.remaining.values()):
            raise RuntimeError(f"could not collect every demo; still missing {self.remaining} (the expert failed on "
                               f"more than {self.cfg.max_attempts_per_demo}x the requested seeds)")
        end = time.perf_counter()
        if self.total:
            self.stats["seconds"] = end - self.t0
            self.stats["startup_seconds"] = self.t_ready - self.t0
            self.stats["demos_per_minute"] = 60.0 * self.stats["demos"] / max(end - self.t_ready, 1e-9)
        atomic_write_json(self.writer.root / "collect_stats.json", self.stats)
        return self.stats


def collect_demos(cfg: CollectionConfig) -> dict:
    """Collect (or complete) ``demos_per_task`` expert demos per task into ``cfg.out``; returns the run stats."""
    if cfg.demos_per_task < 0 or cfg.workers < 1:
        raise ValueError(f"demos_per_task must be >= 0 and workers >= 1, got {cfg.demos_per_task}, {cfg.workers}")
    check_engine(cfg.engine)
    if cfg.engine == "ray":
        from .ray_engine import collect_demos_ray

        return collect_demos_ray(cfg)
    run = CollectionRun(cfg)
    if run.total == 0:
        return run.close()
    ctx = torch.multiprocessing.get_context("spawn")
    results = ctx.Queue()
    W = cfg.workers

    def spawn(w):
        jobs = ctx.Queue()
        proc = ctx.Process(target=_demo_worker, args=(w, list(cfg.tasks), env_kwargs_of(cfg), run.spec, jobs, results),
                           daemon=True)
        proc.start()
        return proc, jobs

    # Two demos queued per worker, so it starts the next one while the driver commits the last.
    depth = 2
    workers = [spawn(w) for w in range(W)]
    held: list[list] = [[] for _ in range(W)]  # jobs handed to each worker, oldest first
    run.prepare()

    def submit(w):
        while len(held[w]) < depth:
            job = run.next_job()
            if job is None:
                return
            held[w].append(job)
            workers[w][1].put(job)

    with run:
        try:
            for w in range(W):
                submit(w)
            while any(held):
                try:
                    kind, w, payload = results.get(timeout=1.0)
                except queue.Empty:
                    for w, (proc, _) in enumerate(workers):
                        if not proc.is_alive() and held[w]:
                            # died mid-demo: nothing of its demos was committed; redo them on a new worker
                            run.redo(held[w])
                            held[w] = []
                            workers[w] = spawn(w)
                            submit(w)
                    continue
                if kind == "ready":
                    run.worker_ready()
                elif kind == "error":
                    raise RuntimeError(f"collection worker {w} failed:\n{payload}")
                else:
                    job, rows, success, variation, instruction = payload
                    held[w].remove(job)
                    run.finish(job, rows, success, variation, instruction)
                    del rows, payload  # release the worker's shared memory
                    submit(w)
        finally:
            for _, jobs in workers:
                jobs.put(None)
            for proc, _ in workers:
                proc.join(timeout=10)
                if proc.is_alive():
                    proc.kill()
    return run.close()


def _demo_worker(w: int, tasks: list[str], env_kwargs: dict, spec: DatasetSpec, jobs, results) -> None:
    """A local collection worker: records whole demos and sends each back once, in shared memory."""
    _die_with_parent()
    try:
        limit_worker_threads(1)
        env = MultiTaskEnv(tasks, **env_kwargs)
        policy = ExpertPolicy()
        results.put(("ready", w, None))
        while (job := jobs.get()) is not None:
            with torch.no_grad():
                rows, success, variation, instruction = record_demo(env, policy, job[0], job[2], spec)
            # every field in one shared-memory block: the queue passes one file descriptor per demo, not ~25
            rows = rows.consolidate(share_memory=True)
            results.put(("done", w, (job, rows, success, variation, instruction)))
        env.close()
    except Exception:  # noqa: BLE001 - reported to the driver, which fails loudly
        import traceback

        results.put(("error", w, traceback.format_exc()))


@functools.cache
def _labels_of(task: str) -> tuple[str, ...]:
    from .registry import make_env

    env = make_env(task, cameras=(), nerf_views=0)
    labels = tuple(env.semantic_labels)
    env.close()
    return labels


def semantic_labels(task: str) -> list[str]:
    """The env's semantic label list of a task (it depends only on the scene; built once per process)."""
    return list(_labels_of(task))
