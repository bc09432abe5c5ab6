"""Learning-speed probe: how well does a model config learn in M minutes of training on the 2-core CPU?

    python recipes/probe.py tasks=[slide_block_to_color_target] minutes=2 seed=4 out=probe.json
    python recipes/probe.py tasks=train minutes=20 +model.overrides.fine.half_size=0.2 out=half20.json

Collects (or reuses) ``demos_per_task + val_demos`` demos per task, trains on the first ``demos_per_task`` for
``minutes`` of wall-clock time, then writes ``out``::

    {"steps", "samples_per_second", "train": {...}, "val": {...}, "success": {"train_scenes", "heldout"}, ...}

``train`` / ``val``: per-head accuracy of the greedy policy (no teacher forcing, no augmentation) on the keyframes of
the training demos / of the held-out demos: translation within 1 cm and 2 cm, rotation within 5 and 10 degrees on
every axis, gripper, collision, overall and per task. ``success``: closed-loop success on the training demos' own
scenes (the memorization check) and on held-out seeds. The checkpoint is kept in ``<out stem>/final.pt`` so the
same model can be looked at again with ``recipes/evaluate.py``.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import torch
from nsactor.agents.cli import recipe_main
from nsactor.agents.dagger import DaggerConfig, MixedDataset, run_dagger_round
from nsactor.agents.diagnostics import action_accuracy
from nsactor.agents.nsactor import count_parameters
from nsactor.agents.nsactor import make_optimizer as make_lamb
from nsactor.agents.training import (
    TrainingClock,
    budget_fraction,
    build_agent,
    data_settings,
    dataset_for_training,
    learning_rate,
    load_policy,
    make_dataset,
    make_tokenizer,
    model_config,
    save_training_checkpoint,
    train_step,
    training_instructions,
    variations_per_scene,
)
from nsactor.envs import resolve_tasks
from nsactor.envs.data import EvalConfig, evaluate_policy, load_demos
from nsactor.envs.data.collection import demos_per_scene
from nsactor.envs.data.io import atomic_write_json
from nsactor.envs.registry import get_task_class
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm


def _demos_per_scene(cfg: DictConfig, task: str) -> int:
    return demos_per_scene(variations_per_scene(cfg.data), get_task_class(task).num_variations)


def make_buffer(cfg: DictConfig, tasks: list[str], settings: dict):
    """Training split (first ``demos_per_task`` demos, augmented batches) and validation split (the next
    ``val_demos``, keyframes only, unaugmented)."""
    n, v = int(cfg.demos_per_task), int(cfg.val_demos)
    for task in tasks if v else ():  # else the first held-out demo shares the last training demo's scene
        m = _demos_per_scene(cfg, task)
        if n % m:
            raise ValueError(f"demos_per_task ({n}) must be a multiple of {task}'s {m} variations per scene "
                             f"(data.variations_per_scene) when val_demos ({v}) > 0, so that no held-out demo "
                             f"shares a training scene")
    root = make_dataset(cfg.data, tasks, n + v, int(cfg.data.seed), progress=cfg.progress, settings=settings)
    train = dataset_for_training(root, cfg.train, int(cfg.seed), demos_per_task=n)
    train_rows = load_demos(root, tasks=tasks, keyframes_only=True, episodes=range(n), verify=False)
    val = load_demos(root, tasks=tasks, keyframes_only=True, episodes=range(n, n + v), verify=False) if v else None
    return train, train_rows, val


def make_model(cfg: DictConfig, model_cfg, dataset, run_dir: Path):
    tokenizer, tok_info = make_tokenizer(cfg.tokenizer, model_cfg, dataset, run_dir, int(cfg.seed),
                                         progress=cfg.progress)
    actor, loss = build_agent(model_cfg, dataset.semantic_labels, tokenizer,
                              instructions=training_instructions(dataset))
    return model_cfg, actor, loss, tok_info


def make_optimizer(train_cfg: DictConfig, loss):
    return make_lamb(loss, lr=float(train_cfg.lr), weight_decay=float(train_cfg.weight_decay),
                     name=str(train_cfg.optimizer))


def training_scenes(cfg: DictConfig, tasks: list[str]) -> int:
    """How many of each task's first scene seeds (``data.seed``) the training demos cover: ``demos_per_task`` over
    the demos a scene holds under variation pairing (``data.variations_per_scene``; the largest over ``tasks``, so
    every task's evaluated scenes were trained on). Without pairing, one scene per demo. The closed loop on them runs
    each scene under its own variation (offset 0), a (scene, instruction) pair the training demos hold; the seeds
    after them are scenes the run never saw."""
    m = max(_demos_per_scene(cfg, t) for t in tasks)
    return -(-int(cfg.demos_per_task) // m)  # a last, partly paired scene was trained on under offset 0


def closed_loop(checkpoint: Path, cfg: DictConfig, tasks: list[str], seed: int, episodes: int) -> dict:
    ecfg = EvalConfig(tasks=tasks, episodes_per_task=episodes, workers=int(cfg.eval.workers), seed=seed,
                      max_keyframes=int(cfg.eval.max_keyframes), progress=bool(cfg.progress),
                      env_kwargs=dict(cameras=tuple(cfg.data.cameras), image_size=int(cfg.data.image_size),
                                      nerf_views=0))
    res = evaluate_policy(functools.partial(load_policy, str(checkpoint)), ecfg)
    return {"mean": res["mean_success"], "seed": seed, "episodes_per_task": episodes,
            "tasks": {t: r["success_rate"] for t, r in res["tasks"].items()},
            "mean_keyframes": {t: r["mean_keyframes"] for t, r in res["tasks"].items()},
            "episodes_per_second": res["episodes_per_second"], "errors": len(res["failed_by_error"])}


@recipe_main("probe")
def main(cfg: DictConfig) -> None:
    t0 = time.perf_counter()
    torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(int(cfg.seed))
    out = Path(cfg.out)
    run_dir = out.with_suffix("")
    run_dir.mkdir(parents=True, exist_ok=True)
    tasks = resolve_tasks(cfg.tasks)
    if float(cfg.minutes) <= 0:
        raise ValueError(f"minutes must be > 0, got {cfg.minutes}")
    max_steps = cfg.get("steps")
    if max_steps is not None and (not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps <= 0):
        raise ValueError(f"steps must be a positive integer or null (a wall-clock budget of minutes), "
                         f"got {max_steps!r}")

    model_cfg = model_config(cfg.model, cfg.data.cameras)
    settings = data_settings(cfg.data, model_cfg, cfg.train)
    dagger = DaggerConfig.of(cfg.train)
    demos, train_rows, val_rows = make_buffer(cfg, tasks, settings)
    dataset = demos
    t_data = time.perf_counter() - t0
    model_cfg, actor, loss, tok_info = make_model(cfg, model_cfg, dataset, run_dir)
    optimizer = make_optimizer(cfg.train, loss)
    print(f"probe: {len(tasks)} tasks, {len(dataset)} training rows, {count_parameters(actor):,} parameters, "
          + (f"{max_steps} steps" if max_steps else f"{cfg.minutes} min"))

    # the budget is wall-clock seconds, or with `steps` a number of steps: the same learning curve on a slower or
    # faster host (its speed moved 2.5x within one session, experiments section 16; compare runs at equal steps)
    clock = TrainingClock()
    max_seconds = None if max_steps else 60.0 * float(cfg.minutes)
    loss.train()
    step, history, rounds = 0, [], []
    round_starts = dagger.round_starts(1.0)  # fractions of the budget; rollouts do not count against it
    total_units, unit = (max_steps, "steps") if max_steps else (int(max_seconds), "s")
    bar = tqdm(total=total_units, desc=f"train ({unit})", disable=not cfg.progress,
               bar_format="{l_bar}{bar}| {n:.0f}/{total}" + unit)
    while (done := budget_fraction(step, max_steps, elapsed := clock.seconds(), max_seconds)) < 1.0:
        if len(rounds) < len(round_starts) and done >= round_starts[len(rounds)]:
            clock.pause()
            path = run_dir / f"dagger_{len(rounds)}.pt"
            save_training_checkpoint(path, loss=loss, optimizer=optimizer, step=step, cfg=model_cfg, run_cfg=cfg,
                                     sampler_generator=None, metrics={"history": history})
            stats = run_dagger_round(dagger, len(rounds), path, cfg.data, tasks, int(cfg.data.seed),
                                     run_dir / "dagger", settings, progress=cfg.progress)
            rounds.append(stats)
            print(f"dagger round {stats['round']}: {stats}")
            rows = dataset_for_training(run_dir / "dagger", cfg.train, int(cfg.seed) + len(rounds))
            dataset = MixedDataset(demos, rows, dagger.ratio)
            clock.resume()
            continue
        lr = learning_rate(cfg.train, step, done)
        total, losses = train_step(loss, optimizer, dataset.sample(), lr)
        step += 1
        bar.n = min(step if max_steps else clock.seconds(), total_units)
        bar.refresh()
        if step % int(cfg.train.log_every) == 0:
            point = {"step": step, "seconds": round(elapsed, 1), "loss": round(float(total), 4)} | {
                k: round(float(v), 4) for k, v in losses.items() if k.startswith(("loss_", "acc_", "vns_"))}
            history.append(point)
            bar.set_postfix(loss=f"{float(total):.2f}", acc_trans_fine=f"{float(losses.get('acc_trans_fine', 0)):.2f}")
    bar.close()
    train_seconds = clock.seconds()
    checkpoint = run_dir / "final.pt"
    save_training_checkpoint(checkpoint, loss=loss, optimizer=optimizer, step=step, cfg=model_cfg, run_cfg=cfg,
                             sampler_generator=None, metrics={"history": history})

    result = {
        "tasks": tasks, "seed": int(cfg.seed), "minutes": float(cfg.minutes),
        "max_steps": max_steps, "steps": step,
        "samples_per_second": round(step * int(cfg.train.batch_size) / train_seconds, 2),
        "step_ms": round(1000 * train_seconds / max(step, 1), 1),
        "train": action_accuracy(actor, train_rows),
        "val": action_accuracy(actor, val_rows) if val_rows is not None else {},
        "dagger": {"rounds": rounds}, "data": settings,
    }
    success = {}
    if cfg.eval.train_scenes:  # the demos' own scenes: scene i of task t is episode_seeds(data.seed, t, ..)[i]
        success["train_scenes"] = closed_loop(checkpoint, cfg, tasks, int(cfg.data.seed),
                                              training_scenes(cfg, tasks))
    if int(cfg.eval.heldout_episodes) > 0:
        success["heldout"] = closed_loop(checkpoint, cfg, tasks, int(cfg.eval.heldout_seed),
                                         int(cfg.eval.heldout_episodes))
    result["success"] = success
    overrides = OmegaConf.to_container(cfg.model.overrides, resolve=True) if cfg.model.get("overrides") else {}
    # the whole resolved config (demos, data pairing, seeds): a row's JSON says what ran without its command line
    result |= {"run_config": OmegaConf.to_container(cfg, resolve=True), "model": model_cfg.to_dict(),
               "overrides": overrides,
               "train_cfg": OmegaConf.to_container(cfg.train, resolve=True), "tokenizer": tok_info, "history": history,
               "timings": {"data_s": round(t_data, 1), "train_s": round(train_seconds, 1),
                           "dagger_s": round(clock.paused, 1),
                           "total_s": round(time.perf_counter() - t0, 1)}, "checkpoint": str(checkpoint)}
    atomic_write_json(out, result)
    brief = {k: result[k] for k in ("steps", "samples_per_second", "step_ms")}
    brief |= {s: {k: v for k, v in result[s].items() if k != "tasks"} for s in ("train", "val") if result[s]}
    brief["success"] = {k: {"mean": v["mean"], "tasks": v["tasks"]} for k, v in success.items()}
    print(json.dumps(brief, indent=1))


if __name__ == "__main__":
    main()
