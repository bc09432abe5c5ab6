"""Factories and helpers shared by the training, evaluation and comparison recipes.

Everything a recipe composes lives here once: the demo dataset (collect or reuse), the tokenizer (load or
pretrain on bird's-eye maps of the demos), the policy built from a checkpoint for evaluation workers, and the
training checkpoint payload with everything ``resume=true`` restores.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import torch
from nsactor.envs.collection import CollectionConfig, collect_demos
from nsactor.envs.dataset import DatasetError, load_demos, read_metadata
from nsactor.modules.condenser import birds_eye_view
from nsactor.modules.teachers import MiniLMLanguageEncoder, SemanticLabelTeacher
from nsactor.modules.vqvae import MultiScaleVQVAE
from omegaconf import DictConfig, OmegaConf

from .checkpoint import load_checkpoint, rng_state, save_checkpoint
from .nsactor import NSactorActor, NSactorConfig, NSactorLoss, PrepareInputs, make_actor, make_loss
from .vqvae_pretrain import load_vqvae_checkpoint, pretrain_vqvae, save_vqvae_checkpoint


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------
def dataset_dir(data_cfg: DictConfig, tasks: list[str], demos_per_task: int, seed: int) -> Path:
    """Where the demos of this data config live (``data.dir`` or a folder named after the config)."""
    if data_cfg.get("dir"):
        return Path(data_cfg.dir)
    key = json.dumps({"tasks": sorted(tasks), "seed": seed, **{k: data_cfg[k] for k in
                      ("cameras", "image_size", "nerf_views", "nerf_image_size", "augment_every")}}, sort_keys=True,
                     default=list)
    return Path(data_cfg.root) / f"demos_{hashlib.sha1(key.encode()).hexdigest()[:10]}"


def make_dataset(data_cfg: DictConfig, tasks: list[str], demos_per_task: int, seed: int, progress: bool = True):
    """Collect the missing demos (resumable) and return the dataset folder."""
    root = dataset_dir(data_cfg, tasks, demos_per_task, seed)
    need = True
    if (root / "metadata.json").exists():
        try:
            have = read_metadata(root).to_json()["demos_per_task"]
            need = any(have.get(t, 0) < demos_per_task for t in tasks)
        except DatasetError:
            need = True
    if need:
        collect_demos(CollectionConfig(
            tasks=list(tasks), demos_per_task=demos_per_task, out=str(root), workers=int(data_cfg.workers),
            seed=seed, cameras=tuple(data_cfg.cameras), image_size=int(data_cfg.image_size),
            nerf_views=int(data_cfg.nerf_views), nerf_image_size=int(data_cfg.nerf_image_size),
            augment_every=int(data_cfg.augment_every), progress=progress))
    return root


# --------------------------------------------------------------------------------------------
# tokenizer
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def bev_maps(dataset, cfg: NSactorConfig, max_maps: int = 4096, batch: int = 32) -> torch.Tensor:
    """Bird's-eye maps of the dataset's keyframe observations (the maps the tokenizer is trained on)."""
    prep = PrepareInputs(cfg)
    data = dataset.data
    n = min(len(data), max_maps)
    idx = torch.linspace(0, len(data) - 1, n).long()
    maps = []
    for i in range(0, n, batch):
        rows = data[idx[i:i + batch]].clone()
        maps.append(birds_eye_view(prep.voxelize(rows), cfg.map_size))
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


def build_agent(cfg: NSactorConfig, semantic_labels: list[str] | None, tokenizer=None):
    enc = language_encoder()
    actor = make_actor(cfg, enc)
    if tokenizer is not None:
        actor.net.tokenizer.load_state_dict(tokenizer.state_dict())
        actor.net.tokenizer.requires_grad_(False)
    teacher = SemanticLabelTeacher(semantic_labels, enc) if semantic_labels else None
    return actor, make_loss(actor, teacher)


def training_payload(loss: NSactorLoss, optimizer, step: int, cfg: NSactorConfig, run_cfg: DictConfig,
                     sampler_generator: torch.Generator | None, metrics: dict) -> dict:
    return {
        "model_config": cfg.to_dict(),
        "run_config": OmegaConf.to_container(run_cfg, resolve=True),
        "loss_state": loss.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": int(step),
        "rng": rng_state(),
        "sampler_rng": sampler_generator.get_state() if sampler_generator is not None else None,
        "metrics": metrics,
    }


def save_training_checkpoint(path: Path, **kw) -> None:
    save_checkpoint(path, training_payload(**kw))


def load_policy(checkpoint: str, record_visuals: bool = False) -> NSactorActor:
    """An eval-mode actor from a training checkpoint (used inside evaluation workers)."""
    data = load_checkpoint(checkpoint)
    cfg = NSactorConfig.from_dict(data["model_config"])
    actor = make_actor(cfg, language_encoder(), record_visuals=record_visuals)
    prefix = "actor."
    state = {k[len(prefix):]: v for k, v in data["loss_state"].items() if k.startswith(prefix)}
    actor.load_state_dict(state)
    return actor.eval()


def dataset_for_training(root: Path, train_cfg: DictConfig, seed: int):
    return load_demos(root, batch_size=int(train_cfg.batch_size), task_uniform=bool(train_cfg.task_uniform),
                      se3_augmentation=bool(train_cfg.se3_augmentation), seed=seed,
                      keyframes_only=not bool(train_cfg.get("use_augmentation_frames", True)))
