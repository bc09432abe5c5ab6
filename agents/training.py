"""Factories and helpers shared by the training, evaluation and comparison recipes.

Everything a recipe composes lives here once: the demo dataset (collect or reuse), the tokenizer (load or
pretrain on bird's-eye maps of the demos), the policy built from a checkpoint for evaluation workers, and the
training checkpoint payload with everything ``resume=true`` restores.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import torch
import torch.distributed as dist
from nsactor.envs import resolve_tasks
from nsactor.envs.data import (
    CollectionConfig,
    DatasetError,
    PerturbConfig,
    SE3AugmentationConfig,
    collect_demos,
    load_demos,
    read_metadata,
)
from nsactor.envs.data.rlbench_import import SOURCE as RLBENCH_SOURCE
from nsactor.envs.keys import INSTRUCTION_ID
from nsactor.envs.sim.arena import SCENE_VERSION
from nsactor.modules.condenser import birds_eye_view
from nsactor.modules.teachers import MiniLMLanguageEncoder, SemanticLabelTeacher
from nsactor.modules.voxelizer import Voxelizer
from nsactor.modules.vqvae import MultiScaleVQVAE
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from .checkpoint import CheckpointError, load_checkpoint, rng_state, save_checkpoint
from .distributed import DistributedContext
from .nsactor import (
    MODEL_SCHEMA_VERSION,
    NSactorActor,
    NSactorConfig,
    NSactorLoss,
    PrepareInputs,
    make_actor,
    make_loss,
    migrate_v3,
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
    key["scene"] = SCENE_VERSION  # demos of another camera rig or table are collected again, not reused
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


def _canonical_yaw(value) -> bool | str:
    """``train.se3_canonical_yaw`` as ``SE3AugmentationConfig.canonical_yaw`` takes it (YAML gives a bool or a str)."""
    return value if isinstance(value, str) else bool(value)


def dataset_for_training(root: Path, train_cfg: DictConfig, seed: int, demos_per_task: int | None = None):
    """The training split: the first ``demos_per_task`` demos of every task (a folder may hold more, e.g. the
    probe's held-out demos), task-uniform batches, SE(3) augmentation as configured."""
    aug = None
    if train_cfg.se3_augmentation:
        aug = SE3AugmentationConfig(yaw_deg=float(train_cfg.get("se3_yaw_deg", SE3AugmentationConfig.yaw_deg)),
                                    canonical_yaw=_canonical_yaw(train_cfg.get("se3_canonical_yaw", False)))
    return load_demos(root, batch_size=int(train_cfg.batch_size), task_uniform=bool(train_cfg.task_uniform),
                      se3_augmentation=aug, seed=seed,
                      keyframes_only=not bool(train_cfg.get("use_augmentation_frames", True)),
                      episodes=range(demos_per_task) if demos_per_task is not None else None)


# --------------------------------------------------------------------------------------------
# the training loop's clock
# --------------------------------------------------------------------------------------------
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
