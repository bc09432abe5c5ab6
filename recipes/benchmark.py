"""Speed and accuracy benchmarks (targets are written down here, never enforced by timed unit tests).

    python recipes/benchmark.py suite=sim out=bench_sim.json

``suite=sim`` writes ``render_obs_ms`` (4 cameras RGB-D 128x128 + point clouds), ``render_extra_views_ms`` (the
19 neural-field views with semantics), ``keyframe_exec_ms`` (median wall time of one expert keyframe),
``ik_solve_ms`` (one goal IK), ``physics_steps_per_s`` and the median / p95 / max TCP pose error after executing
random reachable keyframes, plus a per-task breakdown and the worst task.

``suite=rlbench`` measures the RLBench data path: it collects ``rlbench.demos_per_task`` demos per task (128 px),
exports them in the PerAct layout with RLBench's five cameras (``export_episodes_per_s``, ``export_mb_per_episode``),
then imports the front camera with 1 and 2 workers (``import_episodes_per_s``; spawn start-up included, as a user
sees it). ``rlbench.src=DIR`` imports an existing RLBench folder instead (no collection, no export).

``suite=compile`` times ``torch.compile`` of the whole training step (the loss module, forward and backward) against
eager on the same weights and batch: ``compile_s``, both steps' medians, ``speedup``, the first step's loss
differences and ``break_even_steps`` (``nsactor.agents.benchmarks.compile_suite``).
"""

from __future__ import annotations

import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from nsactor.agents.cli import recipe_main
from nsactor.envs import make_env, resolve_tasks
from nsactor.envs.benchmarks import physics_steps_per_second, pose_accuracy, random_reachable_goals, time_call
from nsactor.envs.data.io import atomic_write_json
from nsactor.envs.seeding import episode_seeds
from omegaconf import DictConfig


def sim_suite(cfg: DictConfig, seed: int) -> dict:
    per_task = {}
    for task in resolve_tasks(cfg.tasks):
        env = make_env(task, image_size=cfg.image_size, nerf_views=cfg.nerf_views)
        env.reset_scene(seed)
        render = time_call(env._camera_observation, cfg.render_repeats)
        nerf = time_call(env._nerf_observation, max(3, cfg.render_repeats // 5)) if cfg.nerf_views else 0.0
        exec_ms = []
        for s in episode_seeds(seed, task, cfg.episodes_per_task):
            env.reset_scene(s)
            for kf in list(env.expert_plan):
                exec_ms.append(env.executor.execute(kf).wall_time * 1000.0)
        per_task[task] = {"render_obs_ms": render, "render_extra_views_ms": nerf,
                          "keyframe_exec_ms": float(np.median(exec_ms)),
                          "keyframe_exec_ms_p95": float(np.percentile(exec_ms, 95))}
        print(f"{task}: " + ", ".join(f"{k}={v:.1f}" for k, v in per_task[task].items()))
        env.close()

    env = make_env(resolve_tasks(cfg.tasks)[0], cameras=(), nerf_views=0)
    env.reset_scene(seed)
    goals = random_reachable_goals(env, 30, np.random.default_rng(seed))
    home = env.sim.data.qpos.copy()
    ik_ms = float(np.median([time_call(lambda g=g: env.ik.solve(home, g.position, g.quaternion, restarts=False), 1, 0)
                             for g in goals]))
    steps = physics_steps_per_second(env)
    acc = pose_accuracy(env, n=cfg.accuracy_goals, seed=seed)
    env.close()

    def worst(key):
        name = max(per_task, key=lambda t: per_task[t][key])
        return {"task": name, "value": per_task[name][key]}

    return {
        "render_obs_ms": float(np.median([r["render_obs_ms"] for r in per_task.values()])),
        "render_extra_views_ms": float(np.median([r["render_extra_views_ms"] for r in per_task.values()])),
        "keyframe_exec_ms": float(np.median([r["keyframe_exec_ms"] for r in per_task.values()])),
        "ik_solve_ms": ik_ms,
        "physics_steps_per_s": steps,
        **acc,
        "worst_task": {k: worst(k) for k in ("render_obs_ms", "render_extra_views_ms", "keyframe_exec_ms")},
        "per_task": per_task,
        "targets": {"render_obs_ms": 15.0, "keyframe_exec_ms": 150.0, "ee_pos_err_mm": 5.0, "ee_rot_err_deg": 3.0},
    }


def rlbench_suite(cfg: DictConfig, seed: int) -> dict:
    from nsactor.envs.data import CollectionConfig, collect_demos
    from nsactor.envs.data.rlbench_export import ExportConfig, export_rlbench
    from nsactor.envs.data.rlbench_import import ImportConfig, import_rlbench

    tmp = Path(tempfile.mkdtemp(prefix="nsactor_rlbench_bench_"))
    try:
        out: dict = {}
        src = Path(cfg.src) if cfg.src else tmp / "rlbench"
        if not cfg.src:
            tasks = resolve_tasks(cfg.tasks)
            collect_demos(CollectionConfig(tasks=tasks, demos_per_task=int(cfg.demos_per_task), out=str(tmp / "ours"),
                                           workers=2, seed=seed, image_size=int(cfg.image_size), nerf_views=0,
                                           progress=False))
            ex = export_rlbench(ExportConfig(src=str(tmp / "ours"), out=str(src), workers=int(cfg.export_workers),
                                             progress=False))
            size = sum(f.stat().st_size for f in src.rglob("*") if f.is_file())
            out |= {"export_episodes_per_s": ex["episodes_per_second"], "export_workers": int(cfg.export_workers),
                    "export_mb_per_episode": size / 1e6 / max(len(ex["episodes"]), 1),
                    "frames_per_episode": float(np.mean([e["frames"] for e in ex["episodes"]]))}
        for w in cfg.import_workers:
            dst = tmp / f"imported_{w}"
            res = import_rlbench(ImportConfig(src=str(src), out=str(dst), cameras=tuple(cfg.cameras), workers=int(w),
                                              progress=False))
            out[f"import_episodes_per_s_w{w}"] = res["episodes_per_second"]
            out["import_episodes"] = res["imported"]
            shutil.rmtree(dst)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@recipe_main("benchmark")
def main(cfg: DictConfig) -> None:
    report = {"machine": {"platform": platform.platform(), "torch_threads": torch.get_num_threads()},
              "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    if cfg.suite not in ("sim", "model", "rlbench", "compile", "all"):
        raise ValueError(f"suite must be one of sim, model, rlbench, compile, all; got {cfg.suite!r}")
    if cfg.suite in ("sim", "all"):
        report.update(sim_suite(cfg.sim, int(cfg.seed)))
    if cfg.suite in ("model", "all"):
        from nsactor.agents.benchmarks import model_suite

        report.update(model_suite(cfg.model, int(cfg.seed)))
    if cfg.suite == "compile":  # not part of "all": minutes of compilation on a CPU
        from nsactor.agents.benchmarks import compile_suite

        report.update(compile_suite(cfg.compile, int(cfg.seed)))
    if cfg.suite == "rlbench":  # not part of "all": it writes a few hundred MB of PNGs
        report.update(rlbench_suite(cfg.rlbench, int(cfg.seed)))
    summary = {k: v for k, v in report.items() if isinstance(v, (int, float))}
    for k, v in summary.items():
        print(f"{k:>24}: {v:.3f}")
    if cfg.out:
        atomic_write_json(cfg.out, report)
        print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
