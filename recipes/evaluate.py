"""Evaluate a checkpoint (or the scripted expert) with parallel env workers on fixed, seeded episodes.

    python recipes/evaluate.py checkpoint=runs/bc_multitask/checkpoints/final.pt tasks=all episodes_per_task=25 \
        workers=2 seed=0 out=DIR

Writes ``DIR/eval.json``: ``{"checkpoint", "seed", "tasks": {NAME: {"success_rate", "episodes",
"mean_keyframes"}}, "mean_success", "episodes_per_second"}`` plus the per-episode outcomes and any episode lost
to a crashed or hung worker (restarted; the episode counts as a failure).
"""

from __future__ import annotations

import functools
from pathlib import Path

from nsactor.agents.cli import recipe_main
from nsactor.agents.rerun_viz import RerunEpisodeLogger, rerun_mode, show_recordings
from nsactor.agents.training import load_policy, policy_source
from nsactor.envs import resolve_tasks
from nsactor.envs.data import EvalConfig, evaluate_policy
from nsactor.envs.data.io import atomic_write_json
from nsactor.envs.experts import ExpertPolicy, oracle_mix_factory
from omegaconf import DictConfig


@recipe_main("evaluate")
def main(cfg: DictConfig) -> None:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    hook = RerunEpisodeLogger(out / "rerun") if rerun_mode(cfg.rerun) != "off" else None
    if cfg.checkpoint == "expert":
        factory = ExpertPolicy
    else:
        if not Path(cfg.checkpoint).exists():
            raise FileNotFoundError(f"checkpoint {cfg.checkpoint!r} does not exist")
        factory = functools.partial(load_policy, policy_source(cfg.checkpoint, cfg.engine), hook is not None,
                                    cfg.get("translation_decode"))
    if cfg.oracle:  # diagnostic: these action fields come from the expert, the rest from the policy
        factory = functools.partial(oracle_mix_factory, factory, tuple(cfg.oracle))
    ecfg = EvalConfig(tasks=resolve_tasks(cfg.tasks), episodes_per_task=int(cfg.episodes_per_task),
                      workers=int(cfg.workers), seed=int(cfg.seed), max_keyframes=int(cfg.max_keyframes),
                      episode_timeout=float(cfg.episode_timeout), progress=bool(cfg.progress),
                      engine=str(cfg.engine), ray_address=cfg.ray.address,
                      env_kwargs=dict(cameras=tuple(cfg.cameras), image_size=int(cfg.image_size), nerf_views=0))
    res = evaluate_policy(factory, ecfg, episode_hook=hook)
    report = {"checkpoint": str(cfg.checkpoint), "oracle": list(cfg.oracle),
              "translation_decode": cfg.get("translation_decode"), **res}
    atomic_write_json(out / "eval.json", report)
    width = max(len(t) for t in res["tasks"])
    for t, r in res["tasks"].items():
        print(f"{t:<{width}}  {100 * r['success_rate']:5.1f}%  ({r['episodes']} episodes, "
              f"{r['mean_keyframes']:.1f} keyframes)")
    print(f"mean success {100 * res['mean_success']:.1f}%, {res['episodes_per_second']:.3f} episodes/s "
          f"with {cfg.workers} workers; {len(res['failed_by_error'])} episodes lost to errors")
    if rerun_mode(cfg.rerun) in ("spawn", "serve"):
        show_recordings(out / "rerun", mode=rerun_mode(cfg.rerun))


if __name__ == "__main__":
    main()
