"""Model measurements for ``recipes/benchmark.py suite=model`` (never enforced by timed unit tests).

- parameter counts of the ``paper`` and ``cpu`` presets (all, and trainable: the tokenizer is frozen);
- the ``cpu`` preset's training step at ``model.batch_size`` (8: loss forward + backward + LAMB step), the same step
  of the ``predictor=none`` ablation (their difference is the next-scale branch's share), and the inference at
  batch 1 with and without the transformer's KV cache and of the ablation; each pair is timed in alternating rounds
  (``model.repeats`` rounds; medians), because this host's speed drifts by tens of percent within minutes;
- achieved GFLOP/s of the training step (FLOPs counted by ``torch.utils.flop_counter``) against a matmul peak
  measured in the same run;
- the ``paper`` preset: one no-grad forward at batch 1 on the CPU (time and resident-memory increase).

``model.overrides`` (nested like ``bc_multitask``'s) applies to both ``cpu`` models, so a branch variant (e.g. the
condensed map's size) is timed as the recipes build it; ``cpu_config`` in the report says which was timed.

The batch is built from a real rendered observation of a registered task (front RGB-D 128x128 and 19
neural-field views), replicated, so voxel occupancy and ray hits are realistic.
"""

from __future__ import annotations

import os
import time

import psutil
import torch
from nsactor.envs import keys as K
from nsactor.envs import make_env
from nsactor.envs.benchmarks import interleaved_ms
from nsactor.envs.geometry import quat_to_discrete_euler
from nsactor.envs.keys import EPISODE_ID, INSTRUCTION_ID, IS_KEYFRAME, NERF_VALID, ROT_BINS
from nsactor.modules.teachers import SemanticLabelTeacher
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from . import keys as A
from .nsactor import NSactorConfig, count_parameters, make_actor, make_loss, make_optimizer
from .training import language_encoder, model_config, train_step


def observation_batch(batch_size: int, task: str = "phone_on_base", image_size: int = 128, nerf_views: int = 19,
                      nerf_image_size: int = 64, seed: int = 0) -> tuple[TensorDict, list[str]]:
    """A training batch made of one rendered observation and its expert action, replicated."""
    env = make_env(task, cameras=("front",), image_size=image_size, nerf_views=nerf_views,
                   nerf_image_size=nerf_image_size)
    env.reset_scene(seed)
    obs = env._observe(reward=None, done=False, success=False)
    kf = env.expert_plan[0]
    labels = env.semantic_labels
    env.close()
    row = TensorDict({
        K.CAMERAS: {"front": obs[K.CAMERAS, "front"].exclude(K.POINTS)},
        K.PROPRIO: obs[K.PROPRIO], K.EE_POSE: obs[K.EE_POSE], K.TASK_ID: obs[K.TASK_ID],
        INSTRUCTION_ID: torch.zeros(1, dtype=torch.int64), EPISODE_ID: torch.zeros(1, dtype=torch.int64),
        IS_KEYFRAME: torch.ones(1, dtype=torch.bool), NERF_VALID: torch.tensor([nerf_views > 0]),
        K.ACTION: {K.POSITION: torch.tensor(kf.position, dtype=torch.float32),
                   K.QUATERNION: torch.tensor(kf.quaternion, dtype=torch.float32),
                   ROT_BINS: torch.from_numpy(quat_to_discrete_euler(kf.quaternion)),
                   K.GRIPPER_OPEN: torch.tensor([kf.gripper_open]),
                   K.IGNORE_COLLISIONS: torch.tensor([kf.ignore_collisions])},
    }, batch_size=[])
    if nerf_views:
        row[K.NERF] = obs[K.NERF]
    batch = torch.stack([row] * batch_size).clone()
    batch[A.LANG_EMBEDDING] = language_encoder().encode([obs[K.INSTRUCTION]] * batch_size)
    return batch, labels


def matmul_peak_gflops(n: int = 2048, repeats: int = 10) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n**3 * repeats / (time.perf_counter() - t0) / 1e9


def cpu_variant(predictor: str, overrides=None) -> NSactorConfig:
    """The ``cpu`` preset with ``predictor`` and the recipes' nested ``model.overrides`` (e.g. a smaller condensed
    map: ``{"map_size": 8, "vqvae": {"image_size": 8, "patch_nums": [1, 2, 4]}, "transformer": {...}}``), so a
    variant is timed exactly as ``bc_multitask`` / ``probe.py`` would build it."""
    group = OmegaConf.create({"preset": "cpu", "predictor": predictor, "overrides": overrides or {}})
    return model_config(group, NSactorConfig.cpu().cameras)


def _train_step_of(model_cfg: NSactorConfig, enc, teacher, batch, wrap=None):
    """``(actor, loss, step)``: per ``step()`` call, the recipes' own training step on ``batch``
    (:func:`nsactor.agents.training.train_step`: loss forward, the divergence check, backward, LAMB step); with
    ``wrap`` (e.g. ``torch.compile``), ``loss`` is ``wrap(loss)`` and the step runs it."""
    a = make_actor(model_cfg, enc)
    lo = make_loss(a, teacher)
    o = make_optimizer(lo)
    lr = o.param_groups[0]["lr"]
    run = wrap(lo) if wrap is not None else lo

    def step():
        train_step(run, o, batch, lr)

    return a, run, step


def step_time_ratio(batch_size: int = 8, rounds: int = 6, calls: int = 4, seed: int = 0) -> dict:
    """The ``cpu`` preset's training step against the ``predictor=none`` ablation's, timed in alternating rounds
    (:func:`interleaved_ms`): ``{"ms": {"var": ms, "none": ms}, "ratio": var / none, "batch_size", "threads"}``.
    ``recipes/compare.py budget=time`` gives the ablation ``ratio`` times the steps (equal wall time)."""
    torch.manual_seed(seed)
    enc = language_encoder()
    batch, labels = observation_batch(int(batch_size), nerf_views=0, seed=seed)
    teacher = SemanticLabelTeacher(labels, enc)
    steps = {p: _train_step_of(cpu_variant(p), enc, teacher, batch)[2] for p in ("var", "none")}
    ms = interleaved_ms(steps, rounds, calls)
    return {"ms": ms, "ratio": ms["var"] / ms["none"], "batch_size": int(batch_size),
            "threads": torch.get_num_threads(), "rounds": int(rounds), "calls": int(calls)}


def model_suite(cfg, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    out: dict = {"params": {}, "params_trainable": {}}
    enc = language_encoder()
    batch, labels = observation_batch(int(cfg.batch_size), seed=seed)
    teacher = SemanticLabelTeacher(labels, enc)
    rounds, calls = int(cfg.repeats), 2

    # cpu preset: training step and inference, and the predictor=none ablation's step (the branch's share), timed
    # in alternating rounds so that the host's drift does not go into their difference
    overrides = cfg.get("overrides")
    actor, loss, nsactor_step = _train_step_of(cpu_variant("var", overrides), enc, teacher, batch)
    ablation, _, ablation_step = _train_step_of(cpu_variant("none", overrides), enc, teacher, batch)
    out["params"]["cpu"] = count_parameters(loss)
    out["params_trainable"]["cpu"] = count_parameters(loss, trainable_only=True)
    ms = interleaved_ms({"var": nsactor_step, "none": ablation_step}, rounds, calls)
    out["train_step_ms"] = ms["var"]
    out["train_step_ms_predictor_none"] = ms["none"]
    out["branch_share_ms"] = out["train_step_ms"] - out["train_step_ms_predictor_none"]
    with FlopCounterMode(display=False) as counter:
        nsactor_step()
    flops = counter.get_total_flops()
    out["train_step_gflop"] = flops / 1e9
    out["gflops_achieved"] = flops / 1e9 / (out["train_step_ms"] / 1000)
    out["gflops_peak"] = matmul_peak_gflops()
    out["efficiency"] = out["gflops_achieved"] / out["gflops_peak"]

    actor.eval()
    one = batch[:1].clone()
    ablation.eval()

    def infer(kv: bool):
        def call():
            # the switch is the refiner's (an attribute set on the actor is read by nothing)
            actor.refiner.module.use_kv_cache = kv
            actor(one.clone())
        return call

    with torch.no_grad():
        ms = interleaved_ms({"kv": infer(True), "nokv": infer(False), "none": lambda: ablation(one.clone())},
                            rounds, 4)
    actor.refiner.module.use_kv_cache = actor.cfg.kv_cache
    out["infer_ms_kv"], out["infer_ms_nokv"], out["infer_ms_predictor_none"] = ms["kv"], ms["nokv"], ms["none"]
    out["batch_size"] = int(cfg.batch_size)
    out["cpu_config"] = {"map_size": actor.cfg.map_size, "patch_nums": list(actor.cfg.vqvae.patch_nums),
                         "transformer_depth": actor.cfg.transformer.depth}

    # paper preset: build, count, one no-grad forward at batch 1
    proc = psutil.Process(os.getpid())
    rss0 = proc.memory_info().rss
    paper = NSactorConfig.paper()
    pactor = make_actor(paper, enc).eval()
    ploss = make_loss(pactor, teacher)
    out["params"]["paper"] = count_parameters(ploss)
    out["params_trainable"]["paper"] = count_parameters(ploss, trainable_only=True)
    out["params_paper_parts"] = {
        name: count_parameters(m) for stage in (pactor.encoder, pactor.refiner, pactor.heads)
        for name, m in stage.module.named_children()} | {
        "feature_field": count_parameters(ploss.field)}
    if cfg.paper_forward:
        pbatch, _ = observation_batch(1, seed=seed)
        t0 = time.perf_counter()
        with torch.no_grad():
            pactor(pbatch)
        out["paper_forward_s"] = time.perf_counter() - t0
        out["paper_forward_rss_gb"] = (proc.memory_info().rss - rss0) / 2**30
    return out


def compile_suite(cfg, seed: int = 0) -> dict:
    """``torch.compile`` of the whole training step against eager: the ``cpu`` preset's loss module compiled as one
    (its forward and, through AOTAutograd, its backward), the same initial weights and batch. Reports the compile
    time (the first ``warm_calls`` compiled steps, less one eager step each), both steps' medians in alternating
    rounds, the first step's losses of both (the outputs' agreement) and the steps after which the compile has paid
    for itself (``break_even_steps``; None when compiled is not faster)."""
    torch.manual_seed(seed)
    enc = language_encoder()
    batch, labels = observation_batch(int(cfg.batch_size), nerf_views=0, seed=seed)
    teacher = SemanticLabelTeacher(labels, enc)
    model_cfg = cpu_variant("var", cfg.get("overrides"))
    torch.manual_seed(seed)
    _, eager_loss, eager_step = _train_step_of(model_cfg, enc, teacher, batch)

    def compile_loss(loss):  # the same initial weights as the eager loss
        loss.load_state_dict(eager_loss.state_dict())
        return torch.compile(loss, mode=cfg.get("mode") or None)

    _, compiled, compiled_step = _train_step_of(model_cfg, enc, teacher, batch, wrap=compile_loss)
    with torch.no_grad():  # agreement of the first step's losses (the same weights, the same batch and draws)
        torch.manual_seed(seed)
        eager_first = eager_loss(batch.clone())
        torch.manual_seed(seed)
        t0 = time.perf_counter()
        compiled_first = compiled(batch.clone())
        no_grad_compile_s = time.perf_counter() - t0
    diffs = {k: abs(float(eager_first[k]) - float(compiled_first[k])) for k in eager_first.keys()
             if k.startswith("loss_")}
    t0 = time.perf_counter()
    for _ in range(int(cfg.warm_calls)):
        compiled_step()
    warm_s = time.perf_counter() - t0
    ms = interleaved_ms({"eager": eager_step, "compiled": compiled_step}, int(cfg.repeats), 2)
    compile_s = no_grad_compile_s + warm_s - int(cfg.warm_calls) * ms["compiled"] / 1000
    saved_ms = ms["eager"] - ms["compiled"]
    return {"compile_s": compile_s, "train_step_ms_eager": ms["eager"], "train_step_ms_compiled": ms["compiled"],
            "speedup": ms["eager"] / ms["compiled"], "first_step_loss_abs_diff": diffs,
            "break_even_steps": (1000 * compile_s / saved_ms) if saved_ms > 0 else None,
            "batch_size": int(cfg.batch_size), "threads": torch.get_num_threads(), "mode": cfg.get("mode")}
