"""GPU check: step time, memory and loss of the ``paper`` preset and the ``cpu`` cascade at GPU batch sizes.

    python recipes/gpu_check.py out=gpu_check.json                      # on a CUDA machine, under 10 minutes
    python recipes/gpu_check.py device=cpu presets=[cpu] steps=3 warmup=1 batch_size.cpu=2 out=x.json  # a dry run

For each preset: build the model on ``device``, train ``steps`` LAMB steps (after ``warmup`` untimed ones) on a batch
of real rendered observations (``agents.benchmarks.observation_batch``: the front RGB-D at 128 px, plus the 19
neural-field views when the preset's rendering loss is on), and record the median and mean step time, samples per
second, the peak memory (``torch.cuda.max_memory_allocated``; resident memory on the CPU), the total loss at the
first and last step, and the inference time at batch 1. A preset that runs out of memory is retried at half the
batch (recorded). Each preset stops early at ``max_seconds``. Writes everything to ``out`` (JSON) as it goes.
Nothing is downloaded: the tokenizer and transformer start from random weights (timing only).
"""

from __future__ import annotations

import os
import platform
import statistics
import time

import psutil
import torch
from nsactor.agents.benchmarks import observation_batch
from nsactor.agents.cli import recipe_main
from nsactor.agents.nsactor import NSactorConfig, count_parameters, make_actor, make_loss, make_optimizer
from nsactor.agents.training import language_encoder, train_step
from nsactor.envs.data.io import atomic_write_json
from nsactor.modules.teachers import SemanticLabelTeacher
from omegaconf import DictConfig

PRESETS = ("paper", "cpu")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_gb(device: torch.device, rss0: int) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    return (psutil.Process(os.getpid()).memory_info().rss - rss0) / 2**30


def run_preset(name: str, batch_size: int, cfg: DictConfig, device: torch.device) -> dict:
    """Train ``cfg.steps`` steps of preset ``name`` at ``batch_size`` on ``device``; the measurements."""
    model_cfg = NSactorConfig.paper() if name == "paper" else NSactorConfig.cpu()
    views = 19 if model_cfg.field.lambda_recon > 0 else 0  # the rows hold what the model reads (data_settings)
    batch, labels = observation_batch(batch_size, nerf_views=views, nerf_image_size=int(cfg.nerf_image_size),
                                      seed=int(cfg.seed))
    enc = language_encoder()
    torch.manual_seed(int(cfg.seed))
    actor = make_actor(model_cfg, enc)
    loss = make_loss(actor, SemanticLabelTeacher(labels, enc) if views else None).to(device)
    optimizer = make_optimizer(loss, lr=float(cfg.lr))
    batch = batch.to(device)
    rss0 = psutil.Process(os.getpid()).memory_info().rss
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times, totals = [], []
    t_start = time.perf_counter()
    for i in range(int(cfg.warmup) + int(cfg.steps)):
        _sync(device)
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bool(cfg.bf16)):
            total, _ = train_step(loss, optimizer, batch, float(cfg.lr))  # the recipes' own step
        _sync(device)
        if i >= int(cfg.warmup):
            times.append((time.perf_counter() - t0) * 1000.0)
            totals.append(float(total.detach()))
        if time.perf_counter() - t_start > float(cfg.max_seconds):
            break
    actor.eval()
    one = batch[:1].clone()
    with torch.no_grad():
        for _ in range(2):
            actor(one.clone())
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(5):
            actor(one.clone())
        _sync(device)
    infer_ms = (time.perf_counter() - t0) * 1000.0 / 5
    return {"batch_size": batch_size, "steps": len(times), "step_ms_median": statistics.median(times),
            "step_ms_mean": statistics.fmean(times), "samples_per_s": 1000.0 * batch_size / statistics.median(times),
            "peak_memory_gb": _peak_gb(device, rss0), "loss_first": totals[0], "loss_last": totals[-1],
            "infer_ms_batch1": infer_ms, "params": count_parameters(loss),
            "params_trainable": count_parameters(loss, trainable_only=True), "nerf_views": views,
            "bf16": bool(cfg.bf16)}


@recipe_main("gpu_check")
def main(cfg: DictConfig) -> None:
    device = torch.device(cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    unknown = [p for p in cfg.presets if p not in PRESETS]
    if unknown:
        raise ValueError(f"presets {unknown}: expected a subset of {PRESETS}")
    report = {"device": str(device), "torch": torch.__version__, "platform": platform.platform(),
              "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
              "time": time.strftime("%Y-%m-%d %H:%M:%S"), "presets": {}}
    for name in cfg.presets:
        b = int(cfg.batch_size[name])
        while True:
            try:
                report["presets"][name] = run_preset(name, b, cfg, device)
                break
            except torch.cuda.OutOfMemoryError:
                report["presets"].setdefault("oom", []).append({"preset": name, "batch_size": b})
                torch.cuda.empty_cache()
                if b == 1:
                    break
                b //= 2
        print(name, report["presets"].get(name))
        if cfg.out:
            atomic_write_json(cfg.out, report)
    if cfg.out:
        print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
