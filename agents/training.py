"""Factories and helpers shared by the training, evaluation and comparison recipes.

Everything a recipe composes lives here once: the demo dataset (collect or reuse), the tokenizer (load or
pretrain on bird's-eye maps of the demos), the policy built from a checkpoint for evaluation workers, and the
training checkpoint payload with everything ``resume=true`` restores.
"""

from __future__ import annotations

import datetime
import functools
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from nsactor.envs import keys as K
from nsactor.envs import resolve_tasks
from nsactor.envs.data import (
    CollectionConfig,
    DatasetError,
    PerturbConfig,
    SE3AugmentationConfig,
    collect_demos,
    collect_labelled_rollouts,
    load_demos,
    read_metadata,
)
from nsactor.envs.data.plan import PlanTolerance
from nsactor.envs.data.rlbench_import import SOURCE as RLBENCH_SOURCE
from nsactor.envs.geometry import quat_to_euler_xyz_deg
from nsactor.envs.keys import INSTRUCTION_ID
from nsactor.modules.condenser import birds_eye_view
from nsactor.modules.teachers import MiniLMLanguageEncoder, SemanticLabelTeacher
from nsactor.modules.voxelizer import Voxelizer
from nsactor.modules.vqvae import MultiScaleVQVAE
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase

from . import keys as A
from .checkpoint import CheckpointError, load_checkpoint, rng_state, save_checkpoint
from .nsactor import (
    MODEL_SCHEMA_VERSION,
    migrate_v3,
    NSactorActor,
    NSactorConfig,
    NSactorLoss,
    PrepareInputs,
    make_actor,
    make_loss,
)
from .vqvae_pretrain import load_vqvae_checkpoint, pretrain_vqvae, save_vqvae_checkpoint


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------
def data_settings(data_cfg: DictConfig, model_cfg: NSactorConfig, train_cfg: DictConfig) -> dict:
    """What the stored rows hold, from what the model reads: ``data.nerf_views: auto`` stores the extra views only
    when the rendering loss is on (``field.lambda_recon > 0``: the ``paper`` preset; the ``cpu`` preset has it off),
    ``data.augment_every: auto`` stores PerAct's demo-augmentation frames only when training reads them
    (``train.use_augmentation_frames``). An explicit number is kept."""
    views, every = data_cfg.get("nerf_views", "auto"), data_cfg.get("augment_every", "auto")
    reads_views = model_cfg.field.lambda_recon > 0
    return {
        "nerf_views": (19 if reads_views else 0) if views == "auto" else int(views),
        "augment_every": (10 if train_cfg.get("use_augmentation_frames", False) else 0) if every == "auto"
        else int(every),
    }


def perturb_config(data_cfg: DictConfig) -> PerturbConfig:
    """``data.perturb`` (DART noise of the demos; absent or zero: clean demos)."""
    p = data_cfg.get("perturb") or {}
    return PerturbConfig(**{k: float(v) for k, v in dict(p).items()})


def variations_per_scene(data_cfg: DictConfig) -> int:
    """``data.variations_per_scene`` (variation-paired demos; absent: 1, every demo its own scene)."""
    return int(data_cfg.get("variations_per_scene", 1) or 1)


def dataset_dir(data_cfg: DictConfig, tasks: list[str], demos_per_task: int, seed: int,
                settings: dict | None = None) -> Path:
    """Where the demos of this data config live (``data.dir`` or a folder named after the config)."""
    if data_cfg.get("dir"):
        return Path(data_cfg.dir)
    settings = settings or {k: data_cfg[k] for k in ("nerf_views", "augment_every")}
    key = {"tasks": sorted(tasks), "seed": seed, **{k: data_cfg[k] for k in ("cameras", "image_size",
                                                                            "nerf_image_size")}, **settings}
    perturb = perturb_config(data_cfg)
    if perturb.active:  # clean demos keep the folder names they had before DART existed
        key["perturb"] = [perturb.translation_m, perturb.rotation_deg, perturb.probability]
    if (paired := variations_per_scene(data_cfg)) > 1:  # and unpaired ones those from before variation pairing
        key["variations_per_scene"] = paired
    key = json.dumps(key, sort_keys=True, default=list)
    return Path(data_cfg.root) / f"demos_{hashlib.sha1(key.encode()).hexdigest()[:10]}"


def collection_config(data_cfg: DictConfig, tasks: list[str], demos_per_task: int, seed: int, out: Path,
                      settings: dict, progress: bool = True, ray_address: str | None = None) -> CollectionConfig:
    return CollectionConfig(
        tasks=list(tasks), demos_per_task=demos_per_task, out=str(out), workers=int(data_cfg.workers),
        seed=seed, cameras=tuple(data_cfg.cameras), image_size=int(data_cfg.image_size),
        nerf_views=int(settings["nerf_views"]), nerf_image_size=int(data_cfg.nerf_image_size),
        augment_every=int(settings["augment_every"]), progress=progress, perturb=perturb_config(data_cfg),
        variations_per_scene=variations_per_scene(data_cfg),
        engine=str(data_cfg.get("engine", "local")), ray_address=ray_address)


def _imported_metadata(data_cfg: DictConfig):
    """The metadata of ``data.dir`` when it holds a dataset imported from RLBench files, else None."""
    root = Path(data_cfg.dir) if data_cfg.get("dir") else None
    if root is None or not (root / "metadata.json").exists():
        return None
    meta = read_metadata(root)
    return meta if meta.collection.get("source") == RLBENCH_SOURCE else None


def imported_dataset(data_cfg: DictConfig) -> Path | None:
    """``data.dir`` when it holds a dataset imported from RLBench files (``recipes/import_rlbench.py``), else None."""
    return Path(data_cfg.dir) if _imported_metadata(data_cfg) is not None else None


def dataset_tasks(tasks_cfg, imported: Path | None) -> list[str]:
    """The run's tasks: our registry's (``resolve_tasks``), or for an imported dataset (``imported_dataset``) its
    tasks (``train`` / ``all``: every task it holds; a list: checked against it)."""
    if imported is None:
        return resolve_tasks(tasks_cfg)
    have = sorted({e.task for e in read_metadata(imported).episodes})
    if isinstance(tasks_cfg, str) and tasks_cfg in ("train", "all"):
        return have
    wanted = [tasks_cfg] if isinstance(tasks_cfg, str) else [str(t) for t in tasks_cfg]
    unknown = sorted(set(wanted) - set(have))
    if unknown:
        raise ValueError(f"tasks {unknown} are not in the imported dataset {imported} (it holds {have})")
    return wanted


def make_dataset(data_cfg: DictConfig, tasks: list[str], demos_per_task: int, seed: int, progress: bool = True,
                 ray_address: str | None = None, settings: dict | None = None):
    """Collect the missing demos (resumable) and return the dataset folder. An imported RLBench dataset is used as
    it is (nothing can be collected for it): it must hold ``demos_per_task`` episodes of every task."""
    settings = settings or {k: data_cfg[k] for k in ("nerf_views", "augment_every")}
    root = dataset_dir(data_cfg, tasks, demos_per_task, seed, settings)
    meta = _imported_metadata(data_cfg)
    if meta is not None:
        have = meta.to_json()["demos_per_task"]
        short = {t: have.get(t, 0) for t in tasks if have.get(t, 0) < demos_per_task}
        if short:
            raise DatasetError(f"{root}: the imported dataset holds {short} episodes, fewer than demos_per_task="
                               f"{demos_per_task}; lower demos_per_task or import more episodes")
        if int(settings["nerf_views"]) > 0:
            raise DatasetError(f"{root}: imported RLBench data have no neural-field views, and this model's "
                               f"rendering loss needs {settings['nerf_views']} (the paper preset); use "
                               f"model.preset=cpu or model.overrides.field.lambda_recon=0")
        return root
    need = True
    if (root / "metadata.json").exists():
        try:
            have = read_metadata(root).to_json()["demos_per_task"]
            need = any(have.get(t, 0) < demos_per_task for t in tasks)
        except DatasetError:
            need = True
    if need:
        collect_demos(collection_config(data_cfg, tasks, demos_per_task, seed, root, settings, progress, ray_address))
    return root


# --------------------------------------------------------------------------------------------
# expert-labelled policy rollouts (DAgger)
# --------------------------------------------------------------------------------------------
DAGGER_FIRST_INDEX = 10_000  # DAgger scenes: episode indices from here on (demos use the first few hundred)


@dataclass(frozen=True)
class DaggerConfig:
    """``train.dagger``: between phases of training, the current policy runs on fresh training scenes and the
    expert labels every state still on its plan (``nsactor.envs.data.collect_labelled_rollouts``)."""

    rounds: int = 0  # 0: off
    episodes_per_task: int = 0  # policy rollouts per task and round (0: off)
    start: float = 0.5  # the first round runs after this fraction of training; the others evenly after it
    ratio: float = 0.5  # fraction of every batch drawn from the DAgger rows (once there are some)
    seeds_per_task: int = 1000  # training scenes reserved for DAgger per task (indices from DAGGER_FIRST_INDEX)
    tcp_m: float = PlanTolerance.tcp_m  # plan tolerances (their defaults are PlanTolerance's)
    tcp_deg: float = PlanTolerance.tcp_deg
    # off-plan states of tasks whose expert replans from the current state (Task.replan: slide) are relabelled with
    # the replanned expert's next keyframe; false: dropped, as for every other task (the default: relabelling did
    # not help at the probe's budget, docs/experiments.md P13-P16)
    replan: bool = False
    replan_limit: int = 0  # at most this many relabelled states per episode, the first ones off the plan (0: no limit)

    def __post_init__(self):
        if self.rounds < 0 or self.episodes_per_task < 0:
            raise ValueError(f"train.dagger.rounds and episodes_per_task must be >= 0, got {self.rounds}, "
                             f"{self.episodes_per_task}")
        if self.enabled and self.rounds * self.episodes_per_task > self.seeds_per_task:
            raise ValueError(f"train.dagger: {self.rounds} rounds x {self.episodes_per_task} episodes per task need "
                             f"{self.rounds * self.episodes_per_task} training scenes per task, but only "
                             f"seeds_per_task={self.seeds_per_task} are reserved; no training seeds left for the "
                             f"later rounds (lower rounds or episodes_per_task, or raise seeds_per_task)")
        if not isinstance(self.replan_limit, int) or self.replan_limit < 0:
            raise ValueError(f"train.dagger.replan_limit={self.replan_limit!r}: expected an int >= 0 (0: no limit)")
        if not 0.0 <= self.start < 1.0:
            raise ValueError(f"train.dagger.start={self.start!r}: expected a fraction of training in [0, 1)")
        if not 0.0 < self.ratio < 1.0:
            raise ValueError(f"train.dagger.ratio={self.ratio!r}: expected a batch fraction in (0, 1)")

    @property
    def enabled(self) -> bool:
        return self.rounds > 0 and self.episodes_per_task > 0

    @classmethod
    def of(cls, train_cfg: DictConfig) -> DaggerConfig:
        d = train_cfg.get("dagger") or {}
        d = OmegaConf.to_container(d, resolve=True) if isinstance(d, DictConfig) else dict(d)
        return cls(**d)

    def round_starts(self, total: float) -> list[float]:
        """When (in steps or seconds of ``total``) each round runs: at ``start``, then evenly up to the end."""
        if not self.enabled:
            return []
        return [total * (self.start + (1.0 - self.start) * r / self.rounds) for r in range(self.rounds)]


def run_dagger_round(dagger: DaggerConfig, round_index: int, checkpoint: Path, data_cfg: DictConfig,
                     tasks: list[str], seed: int, out: Path, settings: dict, progress: bool = True,
                     ray_address: str | None = None) -> dict:
    """One DAgger round: the policy of ``checkpoint`` on ``episodes_per_task`` fresh training scenes per task, the
    on-plan rows appended to the dataset at ``out`` (resumable, atomic per episode)."""
    cfg = collection_config(data_cfg, tasks, dagger.episodes_per_task, seed, out, settings, progress, ray_address)
    cfg = replace(cfg, first_index=DAGGER_FIRST_INDEX + round_index * dagger.episodes_per_task, round=round_index,
                  augment_every=0)
    engine = str(data_cfg.get("engine", "local"))
    factory = functools.partial(load_policy, policy_source(checkpoint, engine))
    stats = collect_labelled_rollouts(cfg, factory, PlanTolerance(tcp_m=dagger.tcp_m, tcp_deg=dagger.tcp_deg),
                                      replan=dagger.replan, replan_limit=dagger.replan_limit)
    # the round as the dataset holds it (a resumed round: the episodes of every attempt)
    meta = read_metadata(out)
    counts = meta.collection.get("rounds", {}).get(str(round_index), {})
    return {"round": round_index, "rows": sum(e.rows for e in meta.episodes if e.round == round_index),
            "episodes": int(counts.get("episodes", 0)), "policy_success": int(counts.get("successes", 0)),
            "on_plan_fraction": round(counts.get("on_plan", 0) / max(counts.get("observed", 0), 1), 4),
            "replanned_rows": int(counts.get("replanned", 0)),
            "seconds": round(stats.get("seconds", 0.0), 1)}


class MixedDataset:
    """Batches of two datasets in a fixed proportion: ``1 - ratio`` of every batch from ``primary`` (the demos),
    ``ratio`` from ``secondary`` (the DAgger rows). Same interface as ``DemoDataset`` for the training loop."""

    def __init__(self, primary, secondary, ratio: float):
        self.primary, self.secondary, self.ratio = primary, secondary, float(ratio)
        self.semantic_labels = primary.semantic_labels

    def __len__(self) -> int:
        return len(self.primary) + len(self.secondary)

    def split(self, batch_size: int, world_size: int = 1) -> tuple[int, int]:
        k = int(round(batch_size * self.ratio / world_size)) * world_size
        k = min(max(k, world_size), batch_size - world_size)
        return batch_size - k, k

    def sample_shard(self, rank: int, world_size: int, batch_size: int) -> TensorDictBase:
        a, b = self.split(batch_size, world_size)
        first = self.primary.sample_shard(rank, world_size, a)
        second = self.secondary.sample_shard(rank, world_size, b)
        k1, k2 = set(first.keys(True, True)), set(second.keys(True, True))
        batch = torch.cat([first.exclude(*(k1 - k2)), second.exclude(*(k2 - k1))])
        # the instruction texts (a non-tensor stack) in batch order, as the loss and the actor read them
        batch.set(K.INSTRUCTION, first.get(K.INSTRUCTION).tolist() + second.get(K.INSTRUCTION).tolist())
        return batch

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        return self.sample_shard(0, 1, int(batch_size or self.primary.buffer._batch_size))

# --------------------------------------------------------------------------------------------
# tokenizer
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def bev_maps(dataset, cfg: NSactorConfig, max_maps: int = 4096, batch: int = 32) -> torch.Tensor:
    """Bird's-eye maps of the dataset's keyframe observations (the maps the tokenizer is trained on)."""
    prep = PrepareInputs(cfg)
    voxelizer = Voxelizer(cfg.voxelizer_config(0))
    data = dataset.data
    n = min(len(data), max_maps)
    idx = torch.linspace(0, len(data) - 1, n).long()
    maps = []
    for i in range(0, n, batch):
        rows = data[idx[i:i + batch]].clone()
        maps.append(birds_eye_view(voxelizer(*prep.point_cloud(rows)), cfg.map_size,
                                   features=cfg.voxel_features))
    return torch.cat(maps)


def make_tokenizer(tok_cfg: DictConfig, cfg: NSactorConfig, dataset, out: Path, seed: int, progress: bool = True):
    """Load the tokenizer (ours or VAR's public checkpoint) or pretrain one on the demos' bird's-eye maps."""
    if cfg.predictor == "none":
        return None, {}
    if tok_cfg.get("var_checkpoint"):
        return MultiScaleVQVAE.from_var_checkpoint(tok_cfg.var_checkpoint, cfg.vqvae), {"source": "var"}
    path = Path(tok_cfg.checkpoint) if tok_cfg.get("checkpoint") else out / "tokenizer.pt"
    if path.exists():
        return load_vqvae_checkpoint(path, cfg.vqvae), {"source": str(path)}
    maps = bev_maps(dataset, cfg, int(tok_cfg.max_maps))
    vq = MultiScaleVQVAE(cfg.vqvae)
    history = pretrain_vqvae(vq, maps, steps=int(tok_cfg.pretrain_steps), batch_size=int(tok_cfg.batch_size),
                             lr=float(tok_cfg.lr), seed=seed, progress=progress)
    save_vqvae_checkpoint(vq, path, step=int(tok_cfg.pretrain_steps))
    return vq, {"source": "pretrained", "maps": int(len(maps)), "history_last": {
        k: (v[-1] if isinstance(v, list) and v else v) for k, v in history.items()}}


# --------------------------------------------------------------------------------------------
# model
# --------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def language_encoder():
    return MiniLMLanguageEncoder()


def training_instructions(dataset) -> list[str]:
    """The distinct instruction strings of the rows a dataset selected (its training vocabulary)."""
    ids = torch.unique(dataset.data[INSTRUCTION_ID].reshape(-1)).tolist()
    return [dataset.instructions[int(i)] for i in ids]


def build_agent(cfg: NSactorConfig, semantic_labels: list[str] | None, tokenizer=None,
                instructions: list[str] | None = None):
    """A fresh actor and its loss. ``instructions``: the training vocabulary, which ``lang_norm="whiten"`` is fitted
    on (a resumed run then loads the fitted statistics from its checkpoint)."""
    enc = language_encoder()
    actor = make_actor(cfg, enc)
    if cfg.lang_norm == "whiten":
        if not instructions:
            raise ValueError("lang_norm='whiten' needs the training instructions to fit on, got none")
        actor.encoder.module.lang_norm.fit(enc.encode(sorted(set(instructions))).float())
    if tokenizer is not None:
        actor.refiner.module.tokenizer.load_state_dict(tokenizer.state_dict())
        actor.refiner.module.tokenizer.requires_grad_(False)
    teacher = SemanticLabelTeacher(semantic_labels, enc) if semantic_labels else None
    return actor, make_loss(actor, teacher)


def training_payload(loss: NSactorLoss, optimizer, step: int, cfg: NSactorConfig, run_cfg: DictConfig,
                     sampler_generator: torch.Generator | None, metrics: dict,
                     extra_generator: torch.Generator | None = None) -> dict:
    return {
        "model_schema": MODEL_SCHEMA_VERSION,
        "model_config": cfg.to_dict(),
        "run_config": OmegaConf.to_container(run_cfg, resolve=True),
        "loss_state": loss.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": int(step),
        "rng": rng_state(),
        "sampler_rng": sampler_generator.get_state() if sampler_generator is not None else None,
        # the DAgger rows' sampler (bc_multitask with train.dagger)
        "extra_sampler_rng": extra_generator.get_state() if extra_generator is not None else None,
        "metrics": metrics,
    }


def save_training_checkpoint(path: Path, **kw) -> None:
    save_checkpoint(path, training_payload(**kw))


def policy_source(checkpoint, engine: str) -> str | bytes:
    """What evaluation workers load the policy from: the path (local workers share this file system) or, for Ray
    workers that may run on other machines, the checkpoint's bytes (shipped once through Ray's object store)."""
    return Path(checkpoint).read_bytes() if engine == "ray" else str(checkpoint)


def load_training_checkpoint(path, loss: NSactorLoss | None = None) -> dict:
    """A training checkpoint in this code's model schema. Schema 3 (one network behind the input preparation) is
    migrated (:func:`~nsactor.agents.nsactor.schema.migrate_v3`): given the ``loss`` it resumes into, its
    optimizer state is reordered to that loss's parameters, otherwise dropped. Older layouts are refused."""
    data = load_checkpoint(path)
    found = data.get("model_schema", 1)
    if found == 3:
        trainable = None if loss is None else [n for n, p in loss.named_parameters() if p.requires_grad]
        data = migrate_v3(data, trainable)
    elif found != MODEL_SCHEMA_VERSION:
        raise CheckpointError(f"{path}: model schema version {found}, this code reads version {MODEL_SCHEMA_VERSION} "
                              f"(the model's layout changed; retrain with this version)")
    return data


def load_policy(checkpoint: str | bytes, record_visuals: bool = False,
                translation_decode: str | None = None) -> NSactorActor:
    """An eval-mode actor from a training checkpoint, a path or the file's bytes (used inside evaluation workers).

    ``translation_decode`` (``"argmax"`` / ``"local_mean"``) overrides the checkpoint's decoding of the translation
    volume (a decoding choice; the weights are the same)."""
    data = load_training_checkpoint(checkpoint)
    cfg = NSactorConfig.from_dict(data["model_config"])
    if translation_decode is not None:
        cfg = replace(cfg, translation_decode=str(translation_decode))
    actor = make_actor(cfg, language_encoder(), record_visuals=record_visuals)
    prefix = "actor."
    state = {k[len(prefix):]: v for k, v in data["loss_state"].items() if k.startswith(prefix)}
    actor.load_state_dict(state)
    return actor.eval()


def dataset_for_training(root: Path, train_cfg: DictConfig, seed: int, demos_per_task: int | None = None):
    """The training split: the first ``demos_per_task`` demos of every task (a folder may hold more, e.g. the
    probe's held-out demos), task-uniform batches, SE(3) augmentation as configured."""
    aug = None
    if train_cfg.se3_augmentation:
        aug = SE3AugmentationConfig(yaw_deg=float(train_cfg.get("se3_yaw_deg", SE3AugmentationConfig.yaw_deg)),
                                    canonical_yaw=bool(train_cfg.get("se3_canonical_yaw", False)))
    return load_demos(root, batch_size=int(train_cfg.batch_size), task_uniform=bool(train_cfg.task_uniform),
                      se3_augmentation=aug, seed=seed,
                      keyframes_only=not bool(train_cfg.get("use_augmentation_frames", True)),
                      episodes=range(demos_per_task) if demos_per_task is not None else None)


# --------------------------------------------------------------------------------------------
# data-parallel training (torchrun + DistributedDataParallel)
# --------------------------------------------------------------------------------------------
TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
# Rank 0 alone evaluates (minutes to hours on CPU) while the other ranks wait in the next collective; the default
# 30 min timeout of a process group would kill a long evaluation.
DIST_TIMEOUT = datetime.timedelta(hours=6)


@dataclass
class DistributedContext:
    """Where this process sits in a data-parallel run (``world_size == 1``: an ordinary one-process run)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def enabled(self) -> bool:
        return dist.is_available() and dist.is_initialized()

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def mean(self, losses: TensorDictBase) -> TensorDictBase:
        """The average over ranks of per-rank scalars (each rank's mean over its equal share = the global mean)."""
        if not self.enabled:
            return losses
        keys = list(losses.keys())
        flat = torch.stack([losses.get(k).detach().float().reshape(()) for k in keys]).to(self.device)
        dist.all_reduce(flat)
        flat /= self.world_size
        return TensorDict({k: v.cpu() for k, v in zip(keys, flat.unbind(0), strict=True)}, batch_size=[])

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is true on any rank (e.g. a wall-clock budget that rank 0 sees run out)."""
        if not self.enabled:
            return bool(flag)
        t = torch.tensor([float(flag)], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def close(self) -> None:
        if self.enabled:
            dist.destroy_process_group()


class TrainingClock:
    """Seconds spent in the training loop itself: ``pause()`` / ``resume()`` around work that should not count (DAgger
    rounds, intermediate evaluations); ``start`` is what an earlier, resumed run had spent."""

    def __init__(self, start: float = 0.0):
        self.start = float(start)
        self._t0 = time.perf_counter()
        self._paused = 0.0
        self._pause_t: float | None = None

    def pause(self) -> None:
        self._pause_t = time.perf_counter()

    def resume(self) -> None:
        if self._pause_t is not None:
            self._paused += time.perf_counter() - self._pause_t
            self._pause_t = None

    def seconds(self) -> float:
        now = self._pause_t if self._pause_t is not None else time.perf_counter()
        return self.start + now - self._t0 - self._paused

    @property
    def paused(self) -> float:
        """Seconds spent paused so far (finished pauses)."""
        return self._paused


def init_distributed(enabled: bool, device: str = "cpu") -> DistributedContext:
    """Join the torchrun process group (gloo on CPU, nccl on CUDA) when ``enabled``; refuses to run without one."""
    dev = torch.device(device)
    if not enabled:
        return DistributedContext(device=dev)
    missing = [v for v in TORCHRUN_VARS if v not in os.environ]
    if missing:
        raise RuntimeError(f"train.distributed=true needs the environment torchrun sets up (missing {missing}); "
                           f"launch with: torchrun --nproc_per_node=2 recipes/bc_multitask.py train.distributed=true "
                           f"[overrides]  (several machines: add --nnodes=N --node_rank=I "
                           f"--rdzv_endpoint=HOST:PORT)")
    local_rank = int(os.environ["LOCAL_RANK"])
    if dev.type == "cuda":
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", timeout=DIST_TIMEOUT)
    return DistributedContext(dist.get_rank(), dist.get_world_size(), local_rank, dev)


class _PlainOutputs(torch.nn.Module):
    """The loss with a plain ``dict`` of tensors as output: DDP looks for the output tensors to find the parameters
    a step did not use, and does not look inside a TensorDict."""

    def __init__(self, loss: NSactorLoss):
        super().__init__()
        self.loss = loss

    def forward(self, batch):
        return dict(self.loss(batch).items())


class DataParallelLoss(torch.nn.Module):
    """``DistributedDataParallel`` around an ``NSactorLoss``: the same TensorDict in, named losses out; gradients are
    averaged over the ranks during ``backward``."""

    def __init__(self, loss: NSactorLoss, ctx: DistributedContext):
        super().__init__()
        from torch.nn.parallel import DistributedDataParallel

        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        # the rendering branch (lambda_recon = 0 in the cpu preset) takes no part in the graph
        self.ddp = DistributedDataParallel(_PlainOutputs(loss), device_ids=ids, find_unused_parameters=True)

    def forward(self, batch) -> TensorDictBase:
        return TensorDict(self.ddp(batch), batch_size=[])


def data_parallel(loss: NSactorLoss, ctx: DistributedContext):
    """``loss`` wrapped for data-parallel training in a distributed run (parameters broadcast from rank 0 when
    wrapped), else ``loss`` itself."""
    return DataParallelLoss(loss, ctx) if ctx.enabled else loss


# --------------------------------------------------------------------------------------------
# model config and optimization
# --------------------------------------------------------------------------------------------
def model_config(model_cfg: DictConfig, cameras) -> NSactorConfig:
    """``NSactorConfig`` of a recipe's ``model`` group: the preset, the predictor, then ``model.overrides``
    (nested like the config itself, e.g. ``+model.overrides.fine.half_size=0.2``)."""
    base = NSactorConfig.preset(model_cfg.preset, predictor=model_cfg.predictor, cameras=tuple(cameras)).to_dict()
    overrides = model_cfg.get("overrides") or {}
    overrides = OmegaConf.to_container(overrides, resolve=True) if isinstance(overrides, DictConfig) else overrides

    def merge(dst: dict, src: dict, path: str = "model.overrides"):
        for k, v in src.items():
            if k not in dst:
                raise KeyError(f"{path}.{k}: no such model setting; valid keys here: {sorted(dst)}")
            if isinstance(v, dict) and isinstance(dst[k], dict):
                merge(dst[k], v, f"{path}.{k}")
            else:
                dst[k] = v

    merge(base, overrides)
    return NSactorConfig.from_dict(base)


def budget_fraction(step: int, max_steps: int | None, seconds: float, max_seconds: float | None) -> float:
    """How much of a training budget is spent: the larger of ``step / max_steps`` and ``seconds / max_seconds``, each
    counted only when its limit is set (None: no limit), so the schedule follows whichever runs out first; 1 or more
    means the budget is spent. Shared by ``bc_multitask`` (steps and a clock) and ``probe`` (steps or a clock)."""
    return max(step / max_steps if max_steps else 0.0, seconds / max_seconds if max_seconds else 0.0)


def learning_rate(train_cfg: DictConfig, step: int, progress: float) -> float:
    """Linear warm-up over ``warmup_steps``, then constant or cosine decay to zero over ``progress`` in [0, 1]
    (the fraction of the step budget, or of the wall-clock budget of a probe); a pure function, so resuming needs no
    scheduler state."""
    base, warm = float(train_cfg.lr), int(train_cfg.warmup_steps)
    scale = min(1.0, (step + 1) / warm) if warm > 0 else 1.0
    if train_cfg.lr_schedule == "cosine":
        scale *= 0.5 * (1.0 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
    elif train_cfg.lr_schedule != "constant":
        raise ValueError(f"train.lr_schedule must be 'constant' or 'cosine', got {train_cfg.lr_schedule!r}")
    return base * scale


def train_step(loss: NSactorLoss, optimizer, batch, lr: float,
               ctx: DistributedContext | None = None) -> tuple[torch.Tensor, TensorDictBase]:
    """One optimization step on ``batch``; returns the total loss and the named losses / diagnostics.

    ``loss`` may be the ``DistributedDataParallel`` wrapper of an ``NSactorLoss`` (see :func:`data_parallel`)."""
    for group in optimizer.param_groups:
        group["lr"] = lr
    losses = loss(batch)
    total = NSactorLoss.total(losses)
    finite = torch.isfinite(total.detach()).float().reshape(1)
    if ctx is not None and ctx.enabled:  # every rank stops together (one rank alone in backward would hang)
        finite = finite.to(ctx.device)
        dist.all_reduce(finite, op=dist.ReduceOp.MIN)
    if not bool(finite.item()):
        # stop rather than train on NaNs for the rest of the run; resume=true continues from the last checkpoint
        parts = {k: round(float(v), 3) for k, v in losses.items() if k.startswith("loss_")}
        raise FloatingPointError(f"training diverged: total loss {float(total)} at lr {lr:g} ({parts}) on this "
                                 f"rank or another; lower train.lr (LAMB's relative step) and resume from the last "
                                 f"checkpoint")
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    return total.detach(), losses.detach()


def heldout_accuracy(actor: NSactorActor, root: Path, tasks: list[str], demos_per_task: int,
                     heldout_demos: int) -> dict:
    """:func:`action_accuracy` on the keyframes of the episodes after the training split (per-task indices
    ``demos_per_task .. demos_per_task + heldout_demos - 1``): what an imported dataset reports where the closed loop
    cannot run."""
    if heldout_demos <= 0:
        return {"rows": 0, "note": "eval.heldout_demos is 0"}
    try:
        rows = load_demos(root, tasks=tasks, keyframes_only=True, verify=False,
                          episodes=range(demos_per_task, demos_per_task + heldout_demos))
    except DatasetError:
        return {"rows": 0, "note": f"no held-out episodes: {root} holds only the {demos_per_task} training "
                                   f"episodes per task"}
    return action_accuracy(actor, rows)


# --------------------------------------------------------------------------------------------
# where the next-scale branch's signal goes (issue 17)
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def branch_signal(actor: NSactorActor, dataset, other_instructions: list[str], batch_size: int = 16) -> dict:
    """On every row of ``dataset`` (unaugmented, greedy, no teacher forcing): the size of the branch's refinement
    against the encoder's volume (``|v_ns| / |v|``), the transformer's token accuracy on the observation's own token
    pyramid, and how much ``v_ns``, ``v`` and the chosen action change when the row's instruction is replaced by each
    of ``other_instructions`` (relative L2 change of the volumes; the fraction of rows whose translation voxel, rotation
    bins or gripper change). A branch that reads the instruction changes ``v_ns`` more than the FiLM-conditioned
    encoder changes ``v``."""
    if actor.cfg.predictor != "var":
        raise ValueError(f"branch_signal needs predictor='var', the actor has {actor.cfg.predictor!r}")
    was_training = actor.training
    actor.eval()
    qnet = actor.q_network  # its intermediate outputs kept (the actor drops them at inference)
    data, names = dataset.data, dataset.instructions
    ratios, token_hits, rows = [], [], 0
    change = {t: {"v_ns": [], "v": [], "trans": [], "rot": [], "open": []} for t in other_instructions}

    def run(b, texts):
        b = b.exclude(K.ACTION, A.LANG_EMBEDDING).clone()
        b.set(K.INSTRUCTION, texts)
        return qnet(b)

    for i in range(0, len(data), batch_size):
        b = data[i:i + batch_size]
        own = [names[j] for j in b.get(INSTRUCTION_ID).reshape(-1).tolist()]
        out = run(b, own)
        v, v_ns = out.get(A.VOLUME).flatten(1), out.get(A.VOLUME_NS).flatten(1)  # the volume v_ns refines
        ratios.append(v_ns.norm(dim=-1) / v.norm(dim=-1).clamp_min(1e-12))
        token_hits.append((out.get(A.TOKEN_LOGITS).argmax(-1) == out.get(A.TOKEN_TARGETS)).float().mean(-1))
        rows += len(own)
        key = A.Q_TRANS_FINE if A.Q_TRANS_FINE in out.keys() else A.Q_TRANS
        for t in other_instructions:
            alt = run(b, [t] * len(own))
            for name, vol in (("v_ns", A.VOLUME_NS), ("v", A.VOLUME)):
                a, o = alt.get(vol).flatten(1), out.get(vol).flatten(1)
                change[t][name].append((a - o).norm(dim=-1) / o.norm(dim=-1).clamp_min(1e-12))
            change[t]["trans"].append((alt.get(key).flatten(1).argmax(-1) != out.get(key).flatten(1).argmax(-1))
                                      .float())
            change[t]["rot"].append((alt.get(A.Q_ROT).argmax(-1) != out.get(A.Q_ROT).argmax(-1)).any(-1).float())
            change[t]["open"].append((alt.get(A.Q_OPEN).argmax(-1) != out.get(A.Q_OPEN).argmax(-1)).float())
    actor.train(was_training)
    return {"rows": rows, "vns_ratio": round(float(torch.cat(ratios).mean()), 4),
            "token_accuracy": round(float(torch.cat(token_hits).mean()), 4),
            "instruction_change": {t: {k: round(float(torch.cat(v).mean()), 4) for k, v in c.items()}
                                   for t, c in change.items()}}


# --------------------------------------------------------------------------------------------
# accuracy of the greedy policy on demo rows (no teacher forcing)
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def action_accuracy(actor: NSactorActor, dataset, batch_size: int = 32) -> dict:
    """Per-head accuracy of the actor's greedy actions on every row of ``dataset`` (unaugmented), overall and per
    task: translation within 1 cm and 2 cm of the label position, rotation within 5 and 10 degrees on every Euler
    axis (the label's continuous angles against the predicted bin centres, wrapped), gripper and collision."""
    was_training = actor.training
    actor.eval()
    data, names = dataset.data, dataset.instructions
    rows = []
    for i in range(0, len(data), batch_size):
        b = data[i:i + batch_size].clone()
        b.set(K.INSTRUCTION, [names[j] for j in b.get(INSTRUCTION_ID).reshape(-1).tolist()])
        labels = b.get(K.ACTION).clone()
        out = actor(b.exclude(K.ACTION))
        err = (out[K.ACTION, K.POSITION] - labels[K.POSITION]).norm(dim=-1)
        pred_e = quat_to_euler_xyz_deg(out[K.ACTION, K.QUATERNION].numpy())
        true_e = quat_to_euler_xyz_deg(labels[K.QUATERNION].numpy())
        d = np.abs((pred_e - true_e + 180.0) % 360.0 - 180.0).max(-1)
        rows.append(torch.stack([
            err <= 0.01, err <= 0.02, torch.from_numpy(d <= 5.0), torch.from_numpy(d <= 10.0),
            out[K.ACTION, K.GRIPPER_OPEN].reshape(-1) == labels[K.GRIPPER_OPEN].reshape(-1),
            out[K.ACTION, K.IGNORE_COLLISIONS].reshape(-1) == labels[K.IGNORE_COLLISIONS].reshape(-1),
        ], -1).float())
    actor.train(was_training)
    hits = torch.cat(rows)
    keys = ("trans_1cm", "trans_2cm", "rot_5deg", "rot_10deg", "gripper", "collision")

    def summary(mask):
        return {k: round(float(v), 4) for k, v in zip(keys, hits[mask].mean(0), strict=True)} | {
            "rows": int(mask.sum())}

    task_ids = data.get(K.TASK_ID).reshape(-1)
    names_by_id = dataset.task_names
    per_task = {names_by_id[int(t)]: summary(task_ids == t) for t in torch.unique(task_ids)}
    return summary(torch.ones(len(hits), dtype=torch.bool)) | {"tasks": per_task}
