"""Demo collection, a use of the rollout engine: the scripted expert (a TorchRL policy) acts, the rows are kept.

Each worker (a local process or a Ray actor, ``rollout.py``) holds a :class:`~nsactor.envs.multitask.MultiTaskEnv`
(every task, built lazily) for the whole collection and records one complete demo per job (:func:`record_demo`); the
rows come back once per demo and the driver only commits them. Episode ``i`` of task ``t`` uses
``episode_seeds(seed, t, ...)[i]``; a run into an existing folder collects only the indices that are not committed
yet. Demos that do not end in success are discarded, as RLBench does, and the next index is tried.

The DART noise on the expert's keyframes (:class:`PerturbConfig`) is in ``perturbation.py``; DAgger's expert-labelled
rollouts of a policy (``collect_labelled_rollouts``), which run through the same :class:`CollectionRun`, are in
``labelled_rollouts.py``.
"""

from __future__ import annotations

import functools
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from .. import keys as K
from ..experts import ExpertPolicy
from ..geometry import quat_to_discrete_euler
from ..keys import EPISODE_ID, INSTRUCTION_ID, IS_KEYFRAME, NERF_VALID, ROT_BINS
from ..multitask import MultiTaskEnv
from ..registry import get_task_class, task_id
from ..seeding import episode_seeds
from ..sim.arena import SCENE_VERSION, STATIC_CAMERAS, TABLE_HEIGHT
from .io import atomic_write_json
from .perturbation import PerturbConfig  # re-exported: the imports that name this module keep working
from .plan import PlanTolerance, perturbable, reference_states
from .rollout import EngineConfig, WorkerSpec, run_rollouts
from .storage import METADATA, DatasetSpec, DemoWriter, read_metadata, writer_lock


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
    perturb: PerturbConfig = field(default_factory=lambda: PerturbConfig())  # DART noise on the expert's keyframes
    # what the episodes are (recorded in the episode table): "expert" demos, or "dagger" rows of policy rollouts
    source: str = "expert"
    round: int = 0  # the DAgger round that added them
    first_index: int = 0  # episode index of the first job of each task (scene seed = episode_seeds(seed, t, ..)[i])
    keep_all: bool = False  # commit every episode's rows, successful or not, and try no other seeds (DAgger)
    # variation-paired demos: each scene (layout) is recorded under this many variations of the task (its own and
    # the next ones, at most the task's count), so the scene alone does not tell the target; 1 = every demo its own
    # scene and variation (RLBench)
    variations_per_scene: int = 1

    def __post_init__(self):
        if not isinstance(self.perturb, PerturbConfig):
            self.perturb = PerturbConfig(**dict(self.perturb))
        if self.first_index < 0 or self.round < 0:
            raise ValueError(f"first_index and round must be >= 0, got {self.first_index}, {self.round}")
        if int(self.variations_per_scene) != self.variations_per_scene or self.variations_per_scene < 1:
            raise ValueError(f"variations_per_scene must be an int >= 1, got {self.variations_per_scene!r}")


def demos_per_scene(variations_per_scene: int, num_variations: int) -> int:
    """How many consecutive demos of a task share one scene: ``min(variations_per_scene, num_variations)``, >= 1."""
    return max(1, min(int(variations_per_scene), int(num_variations)))


def paired_scene(index: int, variations_per_scene: int, num_variations: int) -> tuple[int, int]:
    """Demo ``index`` of a task -> ``(scene index, variation offset)``: consecutive demos share a scene under
    ``demos_per_scene(..)`` variations (offsets 0, 1, ..), then the next scene follows; the scene's seed is
    ``episode_seeds(seed, task, ..)[scene index]`` and the offset goes to ``Env.reset_scene``."""
    m = demos_per_scene(variations_per_scene, num_variations)
    return index // m, index % m


def env_kwargs_of(cfg: CollectionConfig) -> dict:
    """Keyword arguments of the ``MultiTaskEnv`` every collection worker holds."""
    return dict(cameras=tuple(cfg.cameras), image_size=cfg.image_size, nerf_views=cfg.nerf_views,
                nerf_image_size=cfg.nerf_image_size, max_keyframes=cfg.max_keyframes,
                augment_every=cfg.augment_every, variations_per_scene=cfg.variations_per_scene)


def dataset_spec_of(cfg: CollectionConfig) -> DatasetSpec:
    return DatasetSpec(tuple(cfg.cameras), cfg.image_size, cfg.nerf_views, cfg.nerf_image_size, True)


def rows_for_step(obs: TensorDict, action: TensorDict, nxt: TensorDict | None, spec: DatasetSpec) -> list[TensorDict]:
    """Dataset rows of one env step: the observation with its label ``action``, plus demo-augmentation rows (the
    dense frames in ``nxt``, if any)."""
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
    if nxt is not None and K.AUGMENT in nxt.keys():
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


# the leaves of a step that rows do not store (instruction and task strings, the env's index)
STRING_KEYS = (K.INSTRUCTION, K.TASK, ("next", K.INSTRUCTION), ("next", K.TASK), "env_index", ("next", "env_index"))


def stored_rows(rows: list[TensorDict], spec: DatasetSpec) -> TensorDict:
    """Rows stacked at their stored dtypes (depth float16, semantics int16): workers convert, ship about half the
    bytes, and the driver only writes them."""
    stored = torch.stack(rows)
    for key, leaf in spec.row_template().items(True, True):
        if key in stored.keys(True, True):
            stored.set(key, stored.get(key).to(leaf.dtype))
    return stored


def reset_task(env: MultiTaskEnv, task: str, seed: int, variation_offset: int = 0) -> TensorDict:
    """Reset ``env`` to ``task``'s scene of ``seed`` (its variation moved by ``variation_offset``)."""
    return env.reset(TensorDict({K.TASK_ID: torch.tensor([task_id(task)]), K.EPISODE_SEED: torch.tensor([seed]),
                                 K.VARIATION_OFFSET: torch.tensor([variation_offset])}, batch_size=[]))


def record_demo(env: MultiTaskEnv, policy, task: str, index: int, seed: int, spec: DatasetSpec,
                perturb: PerturbConfig | None = None, variations_per_scene: int = 1):
    """Run the expert on one seeded scene in this process; returns ``(rows, success, variation, instruction)``.

    What every collection worker runs (``episode_fn`` of the rollout engine). The scene is the seed's; ``index``
    gives the variation offset of variation-paired demos (``paired_scene``; 0 when ``variations_per_scene`` is 1).
    With ``perturb`` active (DART), the plan is executed once clean to find its perturbable keyframes,
    then the demo executes noisy versions of them while every row keeps the plan's clean keyframe as its label; the
    noise comes from the scene seed, so a demo is reproducible."""
    _, offset = paired_scene(index, variations_per_scene, env.task_env(task).task.num_variations)
    eligible, rng = [], None
    if perturb is not None and perturb.active:
        tol = PlanTolerance()
        eligible = perturbable(reference_states(env.task_env(task), seed, offset), tol)
        rng = np.random.default_rng([seed, 0xDA27] + ([offset] if offset else []))  # unpaired demos: as before
    td = reset_task(env, task, seed, offset)
    instruction = str(td.get_non_tensor(K.INSTRUCTION))
    obs = td.exclude(*STRING_KEYS)
    rows: list[TensorDict] = []
    k = 0
    while True:
        obs = policy(obs)
        clean = obs[K.ACTION].clone()
        if k < len(eligible) and eligible[k] and rng.random() < perturb.probability:
            pos, quat = perturb.apply(clean[K.POSITION].numpy(), clean[K.QUATERNION].numpy(), rng)
            obs[K.ACTION, K.POSITION] = torch.as_tensor(pos, dtype=torch.float32)
            obs[K.ACTION, K.QUATERNION] = torch.as_tensor(quat, dtype=torch.float32)
        out = env.step(obs).exclude(*STRING_KEYS)
        nxt = out["next"]
        rows += rows_for_step(out, clean, nxt, spec)
        k += 1
        if bool(nxt[K.DONE]) or not bool(nxt[K.EXPERT, K.EXPERT_VALID]):
            return stored_rows(rows, spec), bool(nxt[K.SUCCESS]), int(out[K.VARIATION]), instruction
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
            "scene_version": SCENE_VERSION, "table_height": TABLE_HEIGHT,
        }
        if (Path(cfg.out) / METADATA).exists():  # completing a dataset of another rig would mix two scenes
            had = read_metadata(cfg.out).collection.get("scene_version", 1)
            if had != SCENE_VERSION:
                raise ValueError(f"{cfg.out}: its demos were rendered under scene version {had} (other cameras or "
                                 f"table), this simulator is version {SCENE_VERSION}; collect into another out")
        if cfg.source == "expert" and (Path(cfg.out) / METADATA).exists():  # pairing is one rule for every demo
            had = int(read_metadata(cfg.out).collection.get("variations_per_scene", 1))
            if had != cfg.variations_per_scene:
                raise ValueError(f"{cfg.out}: its demos were collected with variations_per_scene={had}; completing "
                                 f"them with {cfg.variations_per_scene} would mix two scene rules (use another out)")
        if cfg.source == "expert":  # the demos' noise is a property of the whole dataset
            collection["perturb"] = {k: getattr(cfg.perturb, k) for k in ("translation_m", "rotation_deg",
                                                                          "probability")}
            if cfg.variations_per_scene > 1:  # datasets from before variation pairing keep their metadata
                collection["variations_per_scene"] = int(cfg.variations_per_scene)
        self.writer = DemoWriter(cfg.out, self.spec, capacity=max(1, per_demo * cfg.demos_per_task * len(cfg.tasks)),
                                 collection=collection)
        done = self.writer.committed()
        self.failed = {t: set(v) for t, v in self.writer.meta.collection.get("failed", {}).items()}
        self.jobs: deque = deque()
        self.remaining = {}
        first, attempts = cfg.first_index, 1 if cfg.keep_all else cfg.max_attempts_per_demo
        for t in cfg.tasks:
            have = {i for i in done.get(t, set()) if i >= first}
            need = cfg.demos_per_task - len(have)
            self.remaining[t] = max(need, 0)
            if need <= 0:
                continue
            limit = first + cfg.demos_per_task * attempts
            candidates = [i for i in range(first, limit) if i not in have and i not in self.failed.get(t, set())]
            seeds = episode_seeds(cfg.seed, t, limit)
            n_var = get_task_class(t).num_variations
            # the scene of demo i (paired_scene: demo i itself unless variations_per_scene > 1)
            self.jobs.extend((t, i, seeds[paired_scene(i, cfg.variations_per_scene, n_var)[0]]) for i in candidates)
        self.order = list(self.jobs)  # the commit order
        self.cursor = 0  # commits wait on self.order[cursor]
        self.waiting: dict[tuple, tuple | None] = {}  # finished jobs not yet committed: job -> result (None: failed)
        self._max_waiting = 4 * cfg.workers
        self.total = sum(self.remaining.values())
        self.outstanding = Counter()  # jobs of each task handed to a worker and not finished
        self.stats = {"demos": 0, "workers": cfg.workers, "engine": cfg.engine, "demos_per_minute": 0.0,
                      "bytes_per_transition": self.spec.bytes_per_row(), "failed_demos": 0, "rows": 0,
                      "worker_restarts": 0, "source": cfg.source, "round": cfg.round, "successes": 0,
                      "observed": 0, "on_plan": 0, "replanned": 0}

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
        rows, success, variation, instruction = result[:4]
        t, i, _ = job
        self.outstanding[t] -= 1
        self.stats["successes"] += bool(success)
        if len(result) > 4:  # labelled rollouts: how many of the states seen were on the plan
            info = result[4]
            for k in ("observed", "on_plan", "replanned"):
                self.stats[k] += info[k]
            # kept with the dataset (written with the next commit), so a resumed round reports all of its episodes
            rounds = self.writer.meta.collection.setdefault("rounds", {})
            r = rounds.setdefault(str(self.cfg.round), {})  # counters; a round from before "replanned" lacks it
            for k, v in (("episodes", 1), ("observed", info["observed"]), ("on_plan", info["on_plan"]),
                         ("replanned", info["replanned"]), ("successes", int(bool(success)))):
                r[k] = r.get(k, 0) + v
        kept = (bool(success) or self.cfg.keep_all) and self.remaining[t] > 0
        self.waiting[job] = result if kept and rows is not None else None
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
                    rows, _, variation, instruction = result[:4]
                    self.writer.add_demo(rows, t, i, s, variation, instruction, semantic_labels(t),
                                         source=self.cfg.source, round=self.cfg.round)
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


def run_collection(cfg: CollectionConfig, policy_factory, episode_fn) -> dict:
    """The rollouts that ``cfg.out`` still lacks, each ``episode_fn`` under a ``policy_factory`` policy on a worker
    (demos and labelled policy rollouts share this); returns the collection's stats."""
    if cfg.demos_per_task < 0 or cfg.workers < 1:
        raise ValueError(f"demos_per_task must be >= 0 and workers >= 1, got {cfg.demos_per_task}, {cfg.workers}")
    engine = EngineConfig(engine=cfg.engine, workers=cfg.workers, ray_address=cfg.ray_address, progress=cfg.progress)
    with writer_lock(cfg.out):  # one writer per dataset folder; a second one waits, then adds what is missing
        run = CollectionRun(cfg)
        if run.total == 0:
            return run.close()
        spec = WorkerSpec(tuple(cfg.tasks), env_kwargs_of(cfg), policy_factory,
                          functools.partial(episode_fn, spec=run.spec))
        return run.close(run_rollouts(spec, run, engine, on_start=run.prepare))


def collect_demos(cfg: CollectionConfig) -> dict:
    """Collect (or complete) ``demos_per_task`` expert demos per task into ``cfg.out`` (DART noise with
    ``cfg.perturb``); returns the run stats."""
    return run_collection(cfg, ExpertPolicy, functools.partial(record_demo, perturb=cfg.perturb,
                                                         variations_per_scene=cfg.variations_per_scene))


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
