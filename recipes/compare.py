"""Train and evaluate NSactor and the ``predictor=none`` ablation with identical data, steps and seeds; write one
results table with both rows (mean +- std over seeds), the paired difference per seed with a bootstrap interval,
the heads' training fit at the end and through training (``fit_curves_<budget>.png``), and ``compare.json``.

    python recipes/compare.py seeds=[0,1,2]                    # equal steps (the default budget of bc_multitask)
    python recipes/compare.py seeds=[0,1,2] budget=both        # + equal wall time: the ablation gets the steps
                                                               #   that fit in NSactor's training time
    python recipes/compare.py seeds=[0,1,2] budget=both time_ratio=runs  # the ratio of the equal-steps runs' own
                                                               #   step times (runs made side by side)
    python recipes/compare.py seeds=[0,1,2] run_missing=false  # report the runs finished so far, train nothing
    python recipes/compare.py seeds=[0,1,2] eval_seeds=[1000,2000]  # every final checkpoint on two evaluation
                                                               #   seeds: the evaluation's own noise halved

Each run is ``recipes/bc_multitask.py`` in ``out/<method>_seed<k>`` (equal steps) or ``out/<method>_time_seed<k>``
(equal time), resumable: a finished run is reused, a killed one continues, so a comparison can span sessions. The
runs go in pairs (every method of seed k, then seed k+1), so a partial comparison is already paired. The demos are
shared (same ``data`` settings and demo seed), and every run is evaluated on the same seeded episodes: its own final
evaluation on the first of ``eval_seeds`` (``eval.seed``), ``recipes/evaluate.py`` on the others into
``<run>/eval_seed<S>/``; the tables average the evaluation seeds and the paired difference pools their episodes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from nsactor.agents.cli import recipe_main
from nsactor.agents.comparison import (
    difference_markdown,
    fit_curves,
    fit_markdown,
    fit_summary,
    fit_through_training,
    paired_difference,
    per_seed_success,
    trajectory_markdown,
)
from nsactor.agents.reporting import bar_chart, results_markdown
from nsactor.envs.data.io import atomic_write_json
from omegaconf import DictConfig, OmegaConf

HERE = Path(__file__).resolve().parent
FIT_POINTS = (0.25, 0.5, 0.75, 1.0)  # fractions of each run's steps at which the report gives the heads' fit
BUDGETS = ("steps", "time", "both")


def run_dir(out: Path, method: str, seed: int, budget: str, reference: str) -> Path:
    """The run of ``method`` and ``seed`` under ``budget``; the reference's equal-time run is its equal-steps run."""
    if budget == "steps" or method == reference:
        return out / f"{method}_seed{seed}"
    return out / f"{method}_time_seed{seed}"


def bc_config(overrides: list[str]) -> DictConfig:
    """``bc_multitask.yaml`` with the comparison's overrides (for the step count they set)."""
    base = OmegaConf.load(HERE / "bc_multitask.yaml")
    plain = [o for o in overrides if not o.startswith(("+", "~"))]
    return OmegaConf.merge(base, OmegaConf.from_dotlist(plain)) if plain else base


def time_ratio(cfg: DictConfig, out: Path, bc: DictConfig, kept: dict | None = None) -> dict:
    """NSactor's step time over the ablation's: given (``time_ratio=R``), from the finished equal-steps runs' own
    training loops (``time_ratio=runs``), kept from an earlier call of this comparison (``kept``, the ``equal_time``
    section of its ``compare.json``, so a resumed comparison keeps its step counts), or measured now in alternating
    rounds on the default batch (``agents.benchmarks.step_time_ratio``)."""
    if cfg.time_ratio == "runs":
        return ratio_from_runs(cfg, out)
    if cfg.time_ratio is not None:
        try:
            ratio = float(cfg.time_ratio)
        except (TypeError, ValueError):
            ratio = float("nan")
        if not ratio > 0:
            raise ValueError(f"time_ratio must be a number > 0, 'runs' or null, got {cfg.time_ratio!r}")
        return {"ratio": ratio, "source": "given"}
    if (kept or {}).get("time_ratio"):
        return kept["time_ratio"] | {"source": "kept from an earlier call"}
    import torch
    from nsactor.agents.benchmarks import step_time_ratio

    torch.set_num_threads(int(bc.threads))
    print(f"measuring the step-time ratio (batch {bc.train.batch_size}, {bc.threads} threads) ...")
    return step_time_ratio(int(bc.train.batch_size)) | {"source": "measured"}


def kept_equal_time(out: Path) -> dict:
    """The ``equal_time`` section of an earlier call's ``compare.json`` in ``out`` (empty when there is none)."""
    path = out / "compare.json"
    return json.loads(path.read_text()).get("equal_time", {}) if path.exists() else {}


def ratio_from_runs(cfg: DictConfig, out: Path) -> dict:
    """The reference's mean training-loop step time over each other method's (``timings.step_ms`` of the finished
    equal-steps runs, mean over their seeds): equal wall time as those runs spent it, when they ran under the same
    conditions (e.g. side by side, one thread each). Every method needs at least one finished equal-steps run.
    ``bc_multitask`` writes its timings into ``eval.json`` (``run.json`` holds the results)."""
    step_ms: dict[str, list[float]] = {m: [] for m in cfg.methods}
    for seed in cfg.seeds:
        for method in cfg.methods:
            d = run_dir(out, method, int(seed), "steps", cfg.methods[0])
            if (d / "run.json").exists() and (d / "eval.json").exists():
                ms = json.loads((d / "eval.json").read_text()).get("timings", {}).get("step_ms")
                if ms:
                    step_ms[method].append(float(ms))
    missing = [m for m, v in step_ms.items() if not v]
    if missing:
        raise ValueError(f"time_ratio=runs needs a finished equal-steps run (run.json, and eval.json with "
                         f"timings.step_ms) of every method in {out}; none for {missing}")
    mean = {m: float(np.mean(v)) for m, v in step_ms.items()}
    ref = cfg.methods[0]
    ratios = {m: mean[ref] / mean[m] for m in cfg.methods[1:]}
    return {"ratio": ratios[cfg.methods[1]], "ratios": ratios, "step_ms": mean,
            "runs": {m: len(v) for m, v in step_ms.items()}, "source": "runs"}


def time_budget_steps(cfg: DictConfig, bc: DictConfig, ratio: dict) -> dict[str, int]:
    """Steps per method at equal wall time: the reference keeps ``train.steps``, the others get it times their ratio."""
    ratios = ratio.get("ratios", {})
    steps = int(bc.train.steps)
    return {m: steps if m == cfg.methods[0] else int(round(steps * ratios.get(m, ratio["ratio"]))) for m in cfg.methods}


def train_missing(cfg: DictConfig, out: Path, budget: str, steps: dict[str, int],
                  bc: DictConfig | None = None) -> None:
    """Train every run of ``budget`` that has no ``run.json``; with ``bc``, each finished run (trained now or in an
    earlier call) is evaluated on the further evaluation seeds at once, so a comparison split across calls keeps up."""
    for seed in cfg.seeds:
        for method in cfg.methods:
            d = run_dir(out, method, int(seed), budget, cfg.methods[0])
            if not (d / "run.json").exists() and cfg.run_missing:
                cmd = [sys.executable, str(HERE / "bc_multitask.py"), *list(cfg.overrides),
                       f"model.predictor={method}", f"seed={seed}", f"out={d}", "resume=true"]
                if budget == "time" and method != cfg.methods[0]:  # the reference's run is its equal-steps one
                    cmd.append(f"train.steps={steps[method]}")
                print("running:", " ".join(cmd[1:]), flush=True)
                subprocess.run(cmd, check=True)
            if bc is not None:
                evaluate_run(cfg, d, bc)


def eval_seeds(cfg: DictConfig, bc: DictConfig) -> list[int]:
    """The evaluation seeds of every run: the first is the runs' own ``eval.seed``, the others are evaluated after."""
    seeds = [int(s) for s in (cfg.get("eval_seeds") or [bc.eval.seed])]
    if seeds[0] != int(bc.eval.seed) or len(set(seeds)) != len(seeds):
        raise ValueError(f"eval_seeds must be distinct and start with the runs' eval.seed {int(bc.eval.seed)}, got "
                         f"{seeds}")
    return seeds


def evaluate_run(cfg: DictConfig, d: Path, bc: DictConfig) -> None:
    """A finished run's final checkpoint on the evaluation seeds after the first it lacks, as the run's own final
    evaluation ran (its tasks, episodes, cameras and image size), into ``<run>/eval_seed<S>/eval.json``."""
    if not (d / "run.json").exists() or not cfg.run_missing:
        return
    tasks = bc.tasks if isinstance(bc.tasks, str) else "[" + ",".join(bc.tasks) + "]"
    for s in eval_seeds(cfg, bc)[1:]:
        target = d / f"eval_seed{s}"
        if (target / "eval.json").exists():
            continue
        cmd = [sys.executable, str(HERE / "evaluate.py"), f"checkpoint={d / 'checkpoints' / 'final.pt'}",
               f"tasks={tasks}", f"episodes_per_task={int(bc.eval.episodes_per_task)}", f"seed={s}",
               f"out={target}", f"workers={int(bc.eval.workers)}",
               f"max_keyframes={int(bc.eval.max_keyframes)}", "cameras=[" + ",".join(bc.data.cameras) + "]",
               f"image_size={int(bc.data.image_size)}", f"progress={str(bool(bc.progress)).lower()}"]
        print("evaluating:", " ".join(cmd[1:]), flush=True)
        subprocess.run(cmd, check=True)


def with_eval_seeds(run: dict, d: Path, seeds: list[int]) -> tuple[dict, list[dict]]:
    """``run`` with ``final`` the per-task success averaged over the evaluation seeds it has (its own and those
    in ``eval_seed<S>/``), and the episodes of all of them (a scene seed keys each, so they pool without clashing)."""
    first = json.loads((d / "eval.json").read_text())
    results = [(seeds[0], run["final"], first["episodes"])]
    for s in seeds[1:]:
        path = d / f"eval_seed{s}" / "eval.json"
        if path.exists():
            ev = json.loads(path.read_text())
            results.append((s, {t: r["success_rate"] for t, r in ev["tasks"].items()}, ev["episodes"]))
    final = {t: float(np.mean([r[1][t] for r in results])) for t in run["final"]}
    return run | {"final": final, "eval_seeds": [r[0] for r in results]}, [e for r in results for e in r[2]]


def collect(cfg: DictConfig, out: Path, budget: str, seeds: list[int] | None = None
            ) -> tuple[list[dict], dict[str, dict[int, list[dict]]], dict, dict]:
    """The finished runs, per method and seed their evaluation episodes, per method and seed their training fit at
    quarters of training (``agents.comparison.fit_through_training`` over the last ``fit_last`` before each; the
    fraction 1.0 is ``training_fit``), and per method the folders of the runs with a fit (both by the runs' method
    names). With ``seeds`` (the evaluation seeds), a training seed's runs use the evaluation seeds that all of its
    methods have, so that their episodes pair."""
    runs, episodes, fits, fit_dirs = [], {m: {} for m in cfg.methods}, {}, {}
    seeds = seeds or []
    for seed in cfg.seeds:
        dirs = [run_dir(out, m, int(seed), budget, cfg.methods[0]) for m in cfg.methods]
        done = [d for d in dirs if (d / "run.json").exists()]
        shared = seeds[:1] + [s for s in seeds[1:] if all((d / f"eval_seed{s}" / "eval.json").exists() for d in done)]
        for method, d in zip(cfg.methods, dirs, strict=True):
            if not (d / "run.json").exists():
                continue
            run = json.loads((d / "run.json").read_text())
            if shared:
                run, eps = with_eval_seeds(run, d, shared)
            else:
                eps = json.loads((d / "eval.json").read_text())["episodes"]
            runs.append(run)
            episodes[method][int(seed)] = eps
            fit = fit_through_training(d, FIT_POINTS, float(cfg.fit_last))
            if any(fit.values()):  # keyed by the run's own method name, as the success tables are
                fits.setdefault(run["method"], {})[int(seed)] = fit
                fit_dirs.setdefault(run["method"], []).append(d)
    return runs, episodes, fits, fit_dirs


def summary(cfg: DictConfig, runs: list[dict], episodes: dict, label: str) -> tuple[dict, str]:
    ref = cfg.methods[0]
    success = per_seed_success(runs)
    section = {"success": success,
               "mean": {m: {"mean": float(np.mean([s["mean"] for s in per.values()])),
                            "std": float(np.std([s["mean"] for s in per.values()])), "seeds": len(per)}
                        for m, per in success.items()},
               "difference": {}}
    text = ""
    for other in cfg.methods[1:]:
        if not (set(episodes[ref]) & set(episodes[other])):
            continue
        diff = paired_difference(episodes[ref], episodes[other], n_boot=int(cfg.n_boot), level=float(cfg.level))
        section["difference"][other] = diff
        text += "\n" + difference_markdown(diff, "NSactor" if ref == "var" else ref, f"predictor={other}",
                                           f"Paired difference, {label}")
    return section, text


@recipe_main("compare")
def main(cfg: DictConfig) -> None:
    if cfg.budget not in BUDGETS:
        raise ValueError(f"budget must be one of {BUDGETS}, got {cfg.budget!r}")
    if len(cfg.methods) < 2:
        raise ValueError(f"methods needs a reference and at least one other method, got {list(cfg.methods)}")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    bc = bc_config(list(cfg.overrides))
    report: dict = {"seeds": [int(s) for s in cfg.seeds], "methods": list(cfg.methods), "reference": cfg.methods[0],
                    "overrides": list(cfg.overrides), "budget": cfg.budget, "eval_seeds": eval_seeds(cfg, bc)}
    budgets = ["steps", "time"] if cfg.budget == "both" else [cfg.budget]
    previous = kept_equal_time(out)
    if "time" not in budgets and previous.get("time_ratio"):  # an equal-steps call keeps the measured ratio
        report["equal_time"] = {k: previous[k] for k in ("time_ratio", "steps") if k in previous}
    steps = {m: int(bc.train.steps) for m in cfg.methods}
    text = ""
    for budget in budgets:
        if budget == "time":
            if cfg.time_ratio == "runs":  # the reference's equal-steps runs come first: the ratio is theirs
                train_missing(cfg, out, "steps", steps)
            ratio = time_ratio(cfg, out, bc, previous)
            steps = time_budget_steps(cfg, bc, ratio)
            report["equal_time"] = {"time_ratio": ratio, "steps": steps}
            atomic_write_json(out / "compare.json", report)  # the ratio is kept before any equal-time run starts
        train_missing(cfg, out, budget, steps, bc)  # each run evaluated on the further seeds as it ends
        runs, episodes, fits, fit_dirs = collect(cfg, out, budget, report["eval_seeds"])
        if not runs:
            print(f"no finished runs for budget={budget} in {out}")
            continue
        label = "equal steps" if budget == "steps" else "equal wall time"
        section, diff_text = summary(cfg, runs, episodes, label)
        section["run_steps"] = {r["method"]: r["steps"] for r in runs}  # as the runs recorded them
        if fits:
            section["fit"] = fit_summary({m: {s: f[1.0] for s, f in per.items()} for m, per in fits.items()})
            section["fit_through_training"] = {m: {str(s): {str(p): v for p, v in f.items()} for s, f in per.items()}
                                               for m, per in fits.items()}
            diff_text += "\n" + fit_markdown(section["fit"], f"Training fit, {label}", float(cfg.fit_last))
            diff_text += "\n" + trajectory_markdown(fits, f"Fit through training, {label}", window=float(cfg.fit_last))
            fit_curves(fit_dirs, out / f"fit_curves_{budget}.png")
        key = "equal_steps" if budget == "steps" else "equal_time"
        report[key] = report.get(key, {}) | section
        title = f"NSactor vs the predictor=none ablation, {label}"
        text += results_markdown(runs, title=title) + diff_text + "\n"
        bar_chart(runs, out / f"success_per_task_{budget}.png")
    first = report.get("equal_steps") or report.get("equal_time")
    if first:  # the summary keys: per method, seed and task the success rate, and the difference
        report["success"] = {m: {s: v["tasks"] for s, v in per.items()} for m, per in first["success"].items()}
        if first["difference"]:
            d = next(iter(first["difference"].values()))
            report["difference"] = {k: d[k] for k in ("mean", "ci_low", "ci_high", "level")}
    atomic_write_json(out / "compare.json", report)
    (out / "results.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
