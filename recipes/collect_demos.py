"""Collect expert demos for a list of tasks into a TorchRL replay buffer on disk (resumable, crash-safe).

    python recipes/collect_demos.py tasks=all demos_per_task=10 workers=2 seed=0 out=DIR
    python recipes/collect_demos.py ... perturb.translation_m=0.01 perturb.rotation_deg=5 out=DIR   # DART noise

Re-running into an existing DIR adds only what is missing. ``engine=ray ray.address=HOST:PORT`` runs the workers
as Ray actors on a cluster (``ray.address`` unset: a local Ray instance); the dataset is the same.
Writes ``DIR/collect_stats.json``
(``demos``, ``workers``, ``demos_per_minute``, ``bytes_per_transition``). Open the result with
``nsactor.envs.data.load_demos(DIR)``.
"""

from __future__ import annotations

from nsactor.agents.cli import recipe_main
from nsactor.envs import resolve_tasks
from nsactor.envs.data import CollectionConfig, PerturbConfig, collect_demos
from omegaconf import DictConfig


@recipe_main("collect_demos")
def main(cfg: DictConfig) -> None:
    stats = collect_demos(CollectionConfig(
        tasks=resolve_tasks(cfg.tasks), demos_per_task=int(cfg.demos_per_task), out=str(cfg.out),
        workers=int(cfg.workers), seed=int(cfg.seed), cameras=tuple(cfg.cameras), image_size=int(cfg.image_size),
        nerf_views=int(cfg.nerf_views), nerf_image_size=int(cfg.nerf_image_size),
        augment_every=int(cfg.augment_every), max_keyframes=int(cfg.max_keyframes), progress=bool(cfg.progress),
        engine=str(cfg.engine), ray_address=cfg.ray.address,
        perturb=PerturbConfig(**{k: float(v) for k, v in cfg.perturb.items()}),
        variations_per_scene=int(cfg.variations_per_scene),
    ))
    print(" ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in stats.items()))


if __name__ == "__main__":
    main()
