"""Demo collection, a use of the rollout engine: the scripted expert (a TorchRL policy) acts, the rows are kept.

Each worker (a local process or a Ray actor, ``rollout.py``) holds a :class:`~nsactor.envs.multitask.MultiTaskEnv`
(every task, built lazily) for the whole collection and records one complete demo per job (:func:`record_demo`); the
rows come back once per demo and the driver only commits them. Episode ``i`` of task ``t`` uses
``episode_seeds(seed, t, ...)[i]``; a run into an existing folder collects only the indices that are not committed
yet. Demos that do not end in success are discarded, as RLBench does, and the next index is tried.
"""

from __future__ import annotations

import functools
from collections import Counter, deque
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from .. import keys as K
from ..experts import ExpertPolicy
from ..geometry import quat_to_discrete_euler
from ..keys import EPISODE_ID, INSTRUCTION_ID, IS_KEYFRAME, NERF_VALID, ROT_BINS
from ..multitask import MultiTaskEnv
from ..registry import task_id
from ..seeding import episode_seeds
from ..sim.arena import STATIC_CAMERAS
from .io import atomic_write_json
from .rollout import EngineConfig, WorkerSpec, run_rollouts
from .storage import DatasetSpec, DemoWriter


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


def record_demo(env: MultiTaskEnv, policy, task: str, index: int, seed: int, spec: DatasetSpec):
    """Run the expert on one seeded scene in this process; returns ``(rows, success, variation, instruction)``.

    What every collection worker runs (``episode_fn`` of the rollout engine; ``index`` is not needed: the scene is
    the seed's). The rows already have their stored dtypes (depth float16, semantics int16): workers convert, ship
    about half the bytes, and the driver only writes them."""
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


class CollectionRun:
    """Demo collection as a use of the rollout engine: the writer, the job list (task, index, seed), commits, stats.

    A job is one requested demo index; ``finish`` takes a successful demo for commit (one ``DemoWriter.add_demo``,
    atomic) or records the index as failed (the expert did not succeed on that scene, so the next candidate seed is
    tried). A job lost with its worker is run again: nothing of it was committed.

    Demos are committed in job order (tasks in order, indices in increasing order), not in the order workers finish
    them: a demo that finishes early waits in memory until every earlier job is resolved, so the storage files are
    byte for byte the same whatever the number of workers, the engine or the timing. At most ``_max_waiting`` demos
    wait (about 11 MB each with 19 extra views); beyond that only the job the commits wait on is handed out.
    """

    desc = "demos"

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
        self.order = list(self.jobs)  # the commit order
        self.cursor = 0  # commits wait on self.order[cursor]
        self.waiting: dict[tuple, tuple | None] = {}  # finished jobs not yet committed: job -> result (None: failed)
        self._max_waiting = 4 * cfg.workers
        self.total = sum(self.remaining.values())
        self.outstanding = Counter()  # jobs of each task handed to a worker and not finished
        self.stats = {"demos": 0, "workers": cfg.workers, "engine": cfg.engine, "demos_per_minute": 0.0,
                      "bytes_per_transition": self.spec.bytes_per_row(), "failed_demos": 0, "rows": 0,
                      "worker_restarts": 0}

    def totals(self) -> dict[str, int]:
        return dict(self.remaining)

    def prepare(self) -> None:
        """Build the semantic label lists of the tasks still to collect (one scene build each, a few tenths of a
        second) while the workers start, instead of at each task's first commit, where the workers wait on it."""
        for t, n in self.remaining.items():
            if n > 0:
                semantic_labels(t)

    def next_job(self):
        """The next candidate of a task that still needs more demos than are being recorded. Never more jobs of a
        task run at once than it misses, so the committed indices are the first successful candidates in order,
        however many workers there are and whichever finishes first."""
        head = self.order[self.cursor] if self.cursor < len(self.order) else None
        for k, job in enumerate(self.jobs):
            t = job[0]
            if len(self.waiting) >= self._max_waiting and job != head:
                continue
            if self.remaining[t] - self.outstanding[t] > 0:
                del self.jobs[k]
                self.outstanding[t] += 1
                return job
        return None

    def lost(self, job, reason: str) -> bool:
        return True  # nothing of it was committed: record it again

    def requeue(self, jobs) -> None:
        """Jobs of a dead worker: run them again first, in their order."""
        for t, _, _ in jobs:
            self.outstanding[t] -= 1
        self.jobs.extendleft(reversed(list(jobs)))

    def finish(self, job, result) -> bool:
        rows, success, variation, instruction = result
        t, i, _ = job
        self.outstanding[t] -= 1
        kept = bool(success) and self.remaining[t] > 0
        self.waiting[job] = result if kept else None
        if kept:
            self.remaining[t] -= 1  # reserved now, committed in job order
        elif not success:
            self.failed.setdefault(t, set()).add(i)
            self.writer.meta.collection["failed"] = {k: sorted(v) for k, v in self.failed.items()}
            self.stats["failed_demos"] += 1
        self._commit_ready()
        return kept

    def _commit_ready(self) -> None:
        """Commit the waiting demos whose earlier jobs are all resolved; skip the jobs that will never run (their
        task has all its demos and nothing of it is in flight)."""
        while self.cursor < len(self.order):
            job = self.order[self.cursor]
            t, i, s = job
            if job in self.waiting:
                result = self.waiting.pop(job)
                if result is not None:
                    rows, _, variation, instruction = result
                    self.writer.add_demo(rows, t, i, s, variation, instruction, semantic_labels(t))
                    self.stats["demos"] += 1
                    self.stats["rows"] += len(rows)
            elif not (self.remaining[t] == 0 and self.outstanding[t] == 0):
                return
            self.cursor += 1

    def close(self, engine=None) -> dict:
        if any(n > 0 for n in self.remaining.values()):
            raise RuntimeError(f"could not collect every demo; still missing {self.remaining} (the expert failed on "
                               f"more than {self.cfg.max_attempts_per_demo}x the requested seeds)")
        if engine is not None:
            ready = engine.first_ready_s or 0.0  # throughput counts once a worker is up
            self.stats["seconds"] = engine.seconds
            self.stats["startup_seconds"] = ready
            self.stats["demos_per_minute"] = 60.0 * self.stats["demos"] / max(engine.seconds - ready, 1e-9)
            self.stats["worker_restarts"] = engine.restarts
        atomic_write_json(self.writer.root / "collect_stats.json", self.stats)
        return self.stats


def collect_demos(cfg: CollectionConfig) -> dict:
    """Collect (or complete) ``demos_per_task`` expert demos per task into ``cfg.out``; returns the run stats."""
    if cfg.demos_per_task < 0 or cfg.workers < 1:
        raise ValueError(f"demos_per_task must be >= 0 and workers >= 1, got {cfg.demos_per_task}, {cfg.workers}")
    engine = EngineConfig(engine=cfg.engine, workers=cfg.workers, ray_address=cfg.ray_address, progress=cfg.progress)
    run = CollectionRun(cfg)
    if run.total == 0:
        return run.close()
    spec = WorkerSpec(tuple(cfg.tasks), env_kwargs_of(cfg), ExpertPolicy,
                      functools.partial(record_demo, spec=run.spec))
    return run.close(run_rollouts(spec, run, engine, on_start=run.prepare))


@functools.cache
def _labels_of(task: str) -> tuple[str, ...]:
    from ..registry import make_env

    env = make_env(task, cameras=(), nerf_views=0)
    labels = tuple(env.semantic_labels)
    env.close()
    return labels


def semantic_labels(task: str) -> list[str]:
    """The env's semantic label list of a task (it depends only on the scene; built once per process)."""
    return list(_labels_of(task))
