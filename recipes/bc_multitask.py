"""Multi-task behaviour cloning of NSactor: collect demos, pretrain the tokenizer, train, evaluate, report.

    python recipes/bc_multitask.py                                  # the embedded default (2-core CPU, <= 1 h)
    python recipes/bc_multitask.py model.predictor=none             # GNFactor-like ablation
    python recipes/bc_multitask.py demos_per_task=2 train.steps=20 eval.episodes_per_task=2 out=/tmp/smoke
    python recipes/bc_multitask.py resume=true out=runs/bc_multitask # continue a killed run
    torchrun --nproc_per_node=2 recipes/bc_multitask.py train.distributed=true threads=1   # DDP (README)

The run folder (``out``) receives ``checkpoints/`` (atomic, every ``train.checkpoint_every`` steps and at the
end), ``logs/`` (TorchRL logger), ``eval.json`` (final checkpoint), ``results.md`` (Tables I-III), the bar
chart and training curves, and with ``rerun=save`` one ``.rrd`` per evaluated episode.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import torch
from nsactor.agents.checkpoint import set_rng_state
from nsactor.agents.cli import recipe_main
from nsactor.agents.dagger import DaggerConfig, MixedDataset, run_dagger_round
from nsactor.agents.diagnostics import heldout_accuracy
from nsactor.agents.distributed import data_parallel, init_distributed
from nsactor.agents.nsactor import count_parameters
from nsactor.agents.nsactor import make_optimizer as make_lamb
from nsactor.agents.reporting import (
    bar_chart,
    curve_markdown,
    make_logger,
    read_csv_logger,
    results_markdown,
    success_curve,
    training_curves,
    with_end_point,
)
from nsactor.agents.rerun_viz import RerunEpisodeLogger, rerun_mode, show_recordings
from nsactor.agents.training import (
    TrainingClock,
    budget_fraction,
    build_agent,
    data_settings,
    dataset_for_training,
    dataset_tasks,
    imported_dataset,
    learning_rate,
    load_policy,
    load_training_checkpoint,
    make_dataset,
    make_tokenizer,
    model_config,
    policy_source,
    save_training_checkpoint,
    train_step,
    training_instructions,
)
from nsactor.envs import eval_only_tasks, registered_tasks
from nsactor.envs.data import EvalConfig, evaluate_policy
from nsactor.envs.data.io import atomic_write_json
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm


# --------------------------------------------------------------------------------------------
def make_env_config(cfg: DictConfig, tasks: list[str], episodes: int, seed: int | None = None) -> EvalConfig:
    """Evaluation envs: the policy cameras at the training image size, no extra views (``seed``: eval.seed)."""
    eval_cfg, data_cfg = cfg.eval, cfg.data
    seed = int(eval_cfg.seed) if seed is None else int(seed)
    return EvalConfig(tasks=tasks, episodes_per_task=episodes, workers=int(eval_cfg.workers), seed=seed,
                      max_keyframes=int(eval_cfg.max_keyframes), engine=str(eval_cfg.engine),
                      ray_address=cfg.ray.address, progress=bool(cfg.progress),
                      env_kwargs=dict(cameras=tuple(data_cfg.cameras), image_size=int(data_cfg.image_size),
                                      nerf_views=0))


def make_buffer(cfg: DictConfig, tasks: list[str], settings: dict):
    n = int(cfg.demos_per_task)
    root = make_dataset(cfg.data, tasks, n, int(cfg.data.seed), progress=cfg.progress, ray_address=cfg.ray.address,
                        settings=settings)
    return dataset_for_training(root, cfg.train, int(cfg.seed), demos_per_task=n)


def make_model(cfg: DictConfig, model_cfg, dataset, out: Path):
    tokenizer, tok_info = make_tokenizer(cfg.tokenizer, model_cfg, dataset, out, int(cfg.seed), progress=cfg.progress)
    actor, loss = build_agent(model_cfg, dataset.semantic_labels, tokenizer,
                              instructions=training_instructions(dataset))
    return model_cfg, actor, loss, tok_info


def make_optimizer(train_cfg: DictConfig, loss):
    return make_lamb(loss, lr=float(train_cfg.lr), weight_decay=float(train_cfg.weight_decay),
                     name=str(train_cfg.optimizer))


def evaluate(checkpoint: Path, cfg: DictConfig, tasks: list[str], episodes: int, out: Path | None, rerun: str,
             seed: int | None = None):
    hook = RerunEpisodeLogger(out / "rerun") if (out is not None and rerun != "off") else None
    factory = functools.partial(load_policy, policy_source(checkpoint, cfg.eval.engine), hook is not None)
    res = evaluate_policy(factory, make_env_config(cfg, tasks, episodes, seed), episode_hook=hook)
    res["checkpoint"] = str(checkpoint)
    return res


def curve_point(checkpoint: Path, cfg: DictConfig, tasks: list[str], step: int, seconds: float,
                done: dict[int, dict] | None = None) -> dict:
    """One point of the success-against-training-minutes curve: ``checkpoint`` on every ``eval.curve_seeds`` seed
    (``eval.episodes_per_task`` each); ``done`` holds results already measured for some seeds (the final's)."""
    point = {"minutes": seconds / 60.0, "step": step, "checkpoint": checkpoint.name, "seeds": {}}
    for seed in curve_seeds(cfg):
        res = (done or {}).get(seed) or evaluate(checkpoint, cfg, tasks, int(cfg.eval.episodes_per_task), None,
                                                 "off", seed)
        point["seeds"][str(seed)] = {"mean_success": res["mean_success"],
                                     "tasks": {t: r["success_rate"] for t, r in res["tasks"].items()}}
    point["mean_success"] = sum(v["mean_success"] for v in point["seeds"].values()) / len(point["seeds"])
    return point


def curve_seeds(cfg: DictConfig) -> list[int]:
    return [int(s) for s in (cfg.eval.get("curve_seeds") or [cfg.eval.seed])]


def eval_minutes(cfg: DictConfig) -> list[float]:
    """The training-clock minutes of the curve's evaluations, ascending (train.eval_minutes, positive)."""
    marks = [float(m) for m in (cfg.train.get("eval_minutes") or [])]
    if any(m <= 0 for m in marks):
        raise ValueError(f"train.eval_minutes must be positive training-clock minutes, got {marks}")
    if marks and int(cfg.eval.episodes_per_task) <= 0:  # a curve point is a full evaluation: it needs episodes
        raise ValueError(f"train.eval_minutes {marks} needs eval.episodes_per_task > 0, got "
                         f"{cfg.eval.episodes_per_task}")
    return sorted(marks)


# --------------------------------------------------------------------------------------------
@recipe_main("bc_multitask")
def main(cfg: DictConfig) -> None:
    t_start = time.perf_counter()
    ctx = init_distributed(bool(cfg.train.distributed), str(cfg.train.device))
    torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(int(cfg.seed))  # the same on every rank: identical initial weights, identical data draws
    out = Path(cfg.out)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    last = out / "checkpoints" / "last.pt"
    imported = imported_dataset(cfg.data)
    tasks = dataset_tasks(cfg.tasks, imported)  # an imported RLBench dataset brings its own tasks
    timings = {}

    model_cfg = model_config(cfg.model, cfg.data.cameras)
    settings = data_settings(cfg.data, model_cfg, cfg.train)  # the rows hold what this model reads
    dagger = DaggerConfig.of(cfg.train)
    marks = eval_minutes(cfg)  # the success-against-minutes curve: full evaluations at these training minutes
    # Rank 0 collects the demos and pretrains the tokenizer; the other ranks then open what it wrote.
    if not ctx.is_main:
        ctx.barrier()
    demos = dataset = make_buffer(cfg, tasks, settings)
    timings["data_s"] = time.perf_counter() - t_start
    model_cfg, actor, loss, tok_info = make_model(cfg, model_cfg, dataset, out)
    timings["tokenizer_s"] = time.perf_counter() - t_start - timings["data_s"]
    if ctx.is_main:
        ctx.barrier()
    loss.to(ctx.device)
    optimizer = make_optimizer(cfg.train, loss)
    generator = dataset.buffer._sampler.generator if hasattr(dataset.buffer._sampler, "generator") else None

    dagger_dir = out / "dagger"

    def with_dagger_rows(round_index: int):
        """The demos mixed with every DAgger row so far (a generator of its own, seeded by the round)."""
        rows = dataset_for_training(dagger_dir, cfg.train, int(cfg.seed) + 1 + round_index)
        return MixedDataset(demos, rows, dagger.ratio)

    step, metrics = 0, {"history": [], "train": {}, "dagger": {"rounds": []}}
    if cfg.resume and last.exists():
        ckpt = load_training_checkpoint(last, loss)
        loss.load_state_dict(ckpt["loss_state"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step, metrics = int(ckpt["step"]), ckpt["metrics"]
        metrics.setdefault("dagger", {"rounds": []})
        set_rng_state(ckpt["rng"])
        if generator is not None and ckpt["sampler_rng"] is not None:
            generator.set_state(ckpt["sampler_rng"])
        if metrics["dagger"]["rounds"]:  # the rows of the rounds done before the kill, at their sampler state
            dataset = with_dagger_rows(len(metrics["dagger"]["rounds"]) - 1)
            if ckpt.get("extra_sampler_rng") is not None:
                dataset.secondary.buffer._sampler.generator.set_state(ckpt["extra_sampler_rng"])
        if ctx.is_main:
            print(f"resumed from {last} at step {step}")
    model = data_parallel(loss, ctx)  # DistributedDataParallel in a torchrun run, else the loss itself
    logger = None
    if cfg.logger.backend and ctx.is_main:
        logger = make_logger(cfg.logger.backend, out / "logs", "train", wandb_kwargs={"project": cfg.logger.project})
        if step == 0:
            logger.log_hparams(OmegaConf.to_container(cfg, resolve=True))

    def checkpoint(path: Path):
        if ctx.is_main:  # rank 0 alone writes; every rank holds the same weights and sampler state
            extra = dataset.secondary.buffer._sampler.generator if isinstance(dataset, MixedDataset) else None
            save_training_checkpoint(path, loss=loss, optimizer=optimizer, step=step, cfg=model_cfg, run_cfg=cfg,
                                     sampler_generator=generator, metrics=metrics, extra_generator=extra)

    if ctx.is_main:
        print(f"NSactor ({cfg.model.preset}, predictor={cfg.model.predictor}): {count_parameters(actor):,} "
              f"parameters, {len(dataset):,} transitions of {len(tasks)} tasks"
              + (f"; {ctx.world_size} processes, {int(cfg.train.batch_size) // ctx.world_size} rows each of the "
                 f"global batch {int(cfg.train.batch_size)}" if ctx.enabled else ""))
    loss.train()
    t_train = time.perf_counter()
    step0 = step
    bar = tqdm(total=int(cfg.train.steps), initial=step, desc="train", disable=not (cfg.progress and ctx.is_main))
    steps = int(cfg.train.steps)
    # train.minutes caps the training clock (DAgger rounds and intermediate evaluations do not count against it); the
    # learning-rate schedule and the rounds follow whichever of steps and minutes runs out first
    budget_s = 60.0 * float(cfg.train.minutes) if cfg.train.get("minutes") else None
    clock = TrainingClock(metrics.get("train_seconds", 0.0))

    def progress() -> float:
        return budget_fraction(step, steps, clock.seconds(), budget_s)

    round_starts = dagger.round_starts(1.0)
    metrics.setdefault("curve", [])
    while step < steps and not ctx.any(budget_s is not None and clock.seconds() >= budget_s):
        done_rounds = len(metrics["dagger"]["rounds"])
        if done_rounds < len(round_starts) and progress() >= round_starts[done_rounds]:
            clock.pause()
            # DAgger: the current policy on fresh training scenes, the expert's labels of its on-plan states
            path = out / "checkpoints" / f"dagger_{done_rounds}.pt"
            checkpoint(path)
            if ctx.is_main:
                stats = run_dagger_round(dagger, done_rounds, path, cfg.data, tasks, int(cfg.data.seed), dagger_dir,
                                         settings, progress=cfg.progress, ray_address=cfg.ray.address)
                metrics["dagger"]["rounds"].append(stats)
                print(f"dagger round {done_rounds}: {stats}")
            ctx.barrier()
            if not ctx.is_main:  # every rank records the same rounds
                metrics["dagger"]["rounds"].append({"round": done_rounds})
            dataset = with_dagger_rows(done_rounds)
            checkpoint(last)
            clock.resume()
        batch = dataset.sample_shard(ctx.rank, ctx.world_size, int(cfg.train.batch_size)).to(ctx.device)
        total, losses = train_step(model, optimizer, batch, learning_rate(cfg.train, step, progress()), ctx)
        step += 1
        metrics["train_seconds"] = clock.seconds()
        bar.update(1)
        if step % int(cfg.train.log_every) == 0 or step == int(cfg.train.steps):
            losses = ctx.mean(losses.set("loss", total))  # the global batch's losses, on every rank
            scalars = {k: float(v) for k, v in losses.items()} | {"lr": optimizer.param_groups[0]["lr"]}
            metrics["train"] = scalars
            bar.set_postfix(loss=f"{scalars['loss']:.3f}", acc_trans=f"{scalars['acc_trans']:.2f}")
            if logger is not None:
                logger.log_metrics({f"train/{k}": v for k, v in scalars.items()}, step=step)
        if step % int(cfg.train.checkpoint_every) == 0 or step == int(cfg.train.steps):
            checkpoint(last)
        if int(cfg.train.eval_every) and step % int(cfg.train.eval_every) == 0 and step < int(cfg.train.steps) \
                and ctx.is_main:
            clock.pause()
            path = out / "checkpoints" / f"step_{step}.pt"
            checkpoint(path)
            res = evaluate(path, cfg, tasks, int(cfg.train.eval_episodes), None, "off")
            clock.resume()
            point = {"step": step, "tasks": {t: r["success_rate"] for t, r in res["tasks"].items()},
                     "mean_success": res["mean_success"], "episodes_per_task": int(cfg.train.eval_episodes)}
            metrics["history"].append(point)
            checkpoint(last)
            if logger is not None:
                logger.log_metrics({"eval/mean_success": res["mean_success"]}, step=step)
        done_marks = len(metrics["curve"])
        if done_marks < len(marks) and clock.seconds() >= 60.0 * marks[done_marks] and ctx.is_main:
            clock.pause()
            path = out / "checkpoints" / f"minutes_{marks[done_marks]:g}.pt"
            checkpoint(path)
            metrics["curve"].append(curve_point(path, cfg, tasks, step, clock.seconds()))
            print(f"curve: {metrics['curve'][-1]['mean_success']:.3f} at {marks[done_marks]:g} training minutes")
            checkpoint(last)
            clock.resume()
    bar.close()
    checkpoint(last)  # where a budget stopped it (resume=true then ends at once)
    timings["train_s"] = time.perf_counter() - t_train
    clock.pause()  # the final evaluation below is not training: the curve's end point is at the loop's clock
    timings["train_clock_s"] = clock.seconds()  # the training loop alone (rounds and evaluations excluded)
    timings["steps"] = step
    leg_s = timings["train_clock_s"] - clock.start  # this call's share of the clock (a resume continues it)
    timings["step_ms"] = 1000.0 * leg_s / max(step - step0, 1)
    timings["train_samples_per_second"] = (step - step0) * int(cfg.train.batch_size) / max(leg_s, 1e-9)
    timings["processes"] = ctx.world_size
    final = out / "checkpoints" / "final.pt"
    checkpoint(final)
    ctx.barrier()
    ctx.close()
    if not ctx.is_main:  # rank 0 alone evaluates and reports
        return

    t_eval = time.perf_counter()
    eval_tasks, heldout = tasks, None
    if imported is not None:
        # the closed loop needs the task's simulator: ours has only the registered tasks (the others need RLBench)
        eval_tasks = [t for t in tasks if t in registered_tasks()]
        skipped = [t for t in tasks if t not in eval_tasks]
        if skipped:
            print(f"closed-loop evaluation skipped for {skipped}: not in our MuJoCo suite (evaluating them needs "
                  f"RLBench and CoppeliaSim); per-head accuracy on held-out imported episodes is reported instead")
        heldout = heldout_accuracy(actor, imported, tasks, int(cfg.demos_per_task), int(cfg.eval.heldout_demos))
        print(f"held-out imported episodes, per-head accuracy: {json.dumps(heldout)}")
    if int(cfg.eval.episodes_per_task) > 0 and eval_tasks:
        res = evaluate(final, cfg, eval_tasks, int(cfg.eval.episodes_per_task), out, rerun_mode(cfg.rerun))
    else:  # training only (e.g. tests); eval.json records that nothing was evaluated
        res = {"tasks": {}, "mean_success": float("nan"), "episodes_per_second": 0.0, "episodes": [],
               "failed_by_error": [], "checkpoint": str(final)}
    res["seed"] = int(cfg.eval.seed)
    gen = None
    gen_tasks = eval_only_tasks() if cfg.eval.generalization and int(cfg.eval.episodes_per_task) > 0 \
        and imported is None else []
    if gen_tasks and int(cfg.eval.generalization_episodes) > 0:
        gen = evaluate(final, cfg, gen_tasks, int(cfg.eval.generalization_episodes), out, rerun_mode(cfg.rerun))
        res["generalization"] = {t: r for t, r in gen["tasks"].items()}
    if marks and eval_tasks:  # the curve's last point: the final checkpoint on every curve seed
        metrics["curve"] = with_end_point(metrics["curve"], curve_point(  # once, on a resume too
            final, cfg, eval_tasks, step, timings["train_clock_s"], done={int(cfg.eval.seed): res}))
    timings["eval_s"] = time.perf_counter() - t_eval
    timings["total_s"] = time.perf_counter() - t_start
    res["timings"] = timings
    atomic_write_json(out / "eval.json", {k: res[k] for k in ("checkpoint", "seed", "tasks", "mean_success",
                                                               "episodes_per_second")} | {
        "generalization": res.get("generalization", {}), "timings": timings, "episodes": res["episodes"],
        "failed_by_error": res["failed_by_error"]} | ({"heldout_accuracy": heldout} if heldout is not None else {})
        | ({"curve": metrics["curve"]} if marks else {}))
    if logger is not None:
        logger.log_metrics({"eval/mean_success": res["mean_success"]}, step=step)

    run = {"method": "NSactor" if cfg.model.predictor == "var" else f"predictor={cfg.model.predictor}",
           "seed": int(cfg.seed), "final": {t: r["success_rate"] for t, r in res["tasks"].items()},
           "history": metrics["history"],
           "generalization": {t: r["success_rate"] for t, r in (gen or {"tasks": {}})["tasks"].items()},
           "demos_per_task": int(cfg.demos_per_task), "steps": step,  # the steps run (train.minutes may stop early)
           "steps_limit": int(cfg.train.steps), "minutes": cfg.train.get("minutes"), "dagger": metrics["dagger"],
           "data": settings | {"perturb": OmegaConf.to_container(cfg.data.get("perturb") or {}, resolve=True)},
           "episodes_per_task": int(cfg.eval.episodes_per_task),
           "generalization_episodes": int(cfg.eval.generalization_episodes), "tokenizer": tok_info}
    if marks:
        run["curve"] = metrics["curve"]
    if imported is not None:
        run |= {"data_source": {"rlbench": str(imported)}, "heldout_accuracy": heldout}
    atomic_write_json(out / "run.json", run)
    (out / "results.md").write_text(results_markdown([run]) + _heldout_note(heldout) + _timing_note(timings)
                                    + (curve_markdown(metrics["curve"]) if marks else ""))
    bar_chart([run], out / "success_per_task.png")
    if marks:
        success_curve(metrics["curve"], out / "success_vs_minutes.png")
    if cfg.logger.backend == "csv":
        series = read_csv_logger(out / "logs")
        training_curves(series, out / "training_losses.png",
                        [k for k in series if k.startswith("train/loss")], title="training losses")
        training_curves(series, out / "training_accuracy.png",
                        [k for k in series if k.startswith("train/acc") or k.startswith("eval/")],
                        title="training accuracy and evaluation success")
    if rerun_mode(cfg.rerun) in ("spawn", "serve"):
        show_recordings(out / "rerun", mode=rerun_mode(cfg.rerun))
    print(json.dumps({"mean_success": res["mean_success"], "tasks": {t: r["success_rate"] for t, r in
                                                                     res["tasks"].items()}}, indent=1))
    print(results_markdown([run]).split("## Table II")[0])
    print(f"total wall time {timings['total_s'] / 60:.1f} min (data {timings['data_s']:.0f} s, tokenizer "
          f"{timings['tokenizer_s']:.0f} s, train {timings['train_s']:.0f} s, eval {timings['eval_s']:.0f} s)")


def _heldout_note(heldout: dict | None) -> str:
    """Imported RLBench data: per-head accuracy of the greedy policy on the held-out episodes, per task."""
    if not heldout or not heldout.get("rows"):
        return ""
    cols = ("trans_1cm", "trans_2cm", "rot_5deg", "rot_10deg", "gripper", "collision")
    lines = ["", "## Held-out imported episodes: per-head accuracy of the greedy policy (keyframes)", "",
             "| Task | rows | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for name, r in [*heldout["tasks"].items(), ("all", heldout)]:
        lines.append(f"| {name} | {r['rows']} | " + " | ".join(f"{100 * r[c]:.0f}%" for c in cols) + " |")
    return "\n".join(lines) + "\n"


def _timing_note(t: dict) -> str:
    return (f"\nWall time: {t['total_s'] / 60:.1f} min in total; demos {t['data_s']:.0f} s, tokenizer "
            f"{t['tokenizer_s']:.0f} s, training {t['train_s']:.0f} s, evaluation {t['eval_s']:.0f} s.\n")


if __name__ == "__main__":
    main()
