"""Run the scripted expert of every task on fresh seeded scenes and report its success rate.

    python recipes/check_experts.py tasks=all episodes=50 seed=0 out=experts.json

Writes ``{"tasks": {NAME: {"success_rate", "episodes", "mean_keyframes", "seconds_per_episode"}}}`` and prints a
table. Experts are deterministic given the seed (episode seeds come from ``episode_seeds(seed, task, n)``).
"""

from __future__ import annotations

import time

import numpy as np
from nsactor.agents.cli import recipe_main
from nsactor.envs import make_env, resolve_tasks
from nsactor.envs.data.io import atomic_write_json
from nsactor.envs.seeding import episode_seeds
from nsactor.envs.sim.execution import ExecutionConfig
from omegaconf import DictConfig
from tqdm import tqdm


def run_expert_episode(env, seed: int) -> tuple[bool, int]:
    """Reset to the scene of ``seed`` and let the expert act until success, budget or plan end."""
    env.reset_scene(seed)
    success = False
    while env.keyframe_index < env.max_keyframes and env.keyframe_index < len(env.expert_plan):
        env.executor.execute(env.expert_plan[env.keyframe_index])
        env.keyframe_index += 1
        if env.task.success(env.sim):
            success = True
            break
    return success, env.keyframe_index


def check_task(task: str, episodes: int, seed: int, env_cfg: DictConfig, progress: bool) -> dict:
    env = make_env(task, cameras=(), nerf_views=0, max_keyframes=env_cfg.max_keyframes,
                   execution=ExecutionConfig(magic_grasp=env_cfg.magic_grasp))
    successes, keyframes = [], []
    t0 = time.perf_counter()
    for s in tqdm(episode_seeds(seed, task, episodes), desc=task, disable=not progress, leave=False):
        ok, n = run_expert_episode(env, s)
        successes.append(ok)
        keyframes.append(n)
    elapsed = time.perf_counter() - t0
    env.close()
    return {
        "success_rate": float(np.mean(successes)),
        "episodes": int(episodes),
        "mean_keyframes": float(np.mean(keyframes)),
        "seconds_per_episode": elapsed / max(episodes, 1),
    }


@recipe_main("check_experts")
def main(cfg: DictConfig) -> None:
    tasks = resolve_tasks(cfg.tasks)
    report = {"seed": int(cfg.seed), "tasks": {}}
    for task in tqdm(tasks, desc="tasks", disable=not cfg.progress):
        report["tasks"][task] = check_task(task, int(cfg.episodes), int(cfg.seed), cfg.env, cfg.progress)
    width = max(len(t) for t in tasks)
    print(f"{'task':<{width}}  success  episodes  keyframes  s/episode")
    for task, r in report["tasks"].items():
        print(f"{task:<{width}}  {100 * r['success_rate']:6.1f}%  {r['episodes']:8d}  {r['mean_keyframes']:9.2f}"
              f"  {r['seconds_per_episode']:9.3f}")
    if cfg.out:
        atomic_write_json(cfg.out, report)
        print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
