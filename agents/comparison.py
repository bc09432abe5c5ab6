"""NSactor against its ablation: per-seed success, the paired difference and its bootstrap interval.

Two methods evaluated on the same seeds and the same seeded episodes (``recipes/bc_multitask.py`` gives every
training seed the same evaluation seed, so episode ``(task, index, scene seed)`` is the same scene for both) are
compared episode by episode. The statistic is the difference of the mean success over tasks (every task weighs the
same, as in Table I), averaged over seeds. Its interval comes from a paired bootstrap over episodes: within every
(seed, task) stratum the same resampled episode indices are drawn for both methods, so the scene-to-scene variation
both share cancels and what remains is the variation of their difference.

The interval is over episodes only: with three training seeds a bootstrap over seeds says little, so the per-seed
differences are reported next to it for the reader to judge the spread between seeds.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from .reporting import read_csv_logger

EpisodeKey = tuple[str, int, int]  # (task, index, scene seed)


def _outcomes(episodes: list[dict]) -> dict[str, dict[EpisodeKey, bool]]:
    by_task: dict[str, dict[EpisodeKey, bool]] = defaultdict(dict)
    for e in episodes:
        by_task[e["task"]][(e["task"], int(e["index"]), int(e["seed"]))] = bool(e["success"])
    return by_task


def paired_strata(episodes_a: dict[int, list[dict]], episodes_b: dict[int, list[dict]]
                  ) -> dict[tuple[int, str], tuple[np.ndarray, np.ndarray]]:
    """``{(seed, task): (success_a [n], success_b [n])}`` over the episodes both methods ran, aligned by episode.

    ``episodes_*``: per training seed, the ``episodes`` list of that run's ``eval.json``. A seed or task that only
    one method has, or episodes that do not pair up (different evaluation seeds), raise ``ValueError``.
    """
    seeds = sorted(set(episodes_a) & set(episodes_b))
    if not seeds:
        raise ValueError(f"no training seed in common: {sorted(episodes_a)} against {sorted(episodes_b)}")
    strata = {}
    for s in seeds:
        a, b = _outcomes(episodes_a[s]), _outcomes(episodes_b[s])
        if set(a) != set(b):
            raise ValueError(f"seed {s}: the methods evaluated different tasks: {sorted(a)} against {sorted(b)}")
        for task in sorted(a):
            if set(a[task]) != set(b[task]):
                raise ValueError(f"seed {s}, task {task!r}: the episodes (index, scene seed) differ between the "
                                 "methods; both must be evaluated with the same eval.seed and episodes_per_task")
            keys = sorted(a[task])
            strata[(s, task)] = (np.array([a[task][k] for k in keys], dtype=np.float64),
                                 np.array([b[task][k] for k in keys], dtype=np.float64))
    return strata


def paired_difference(episodes_a: dict[int, list[dict]], episodes_b: dict[int, list[dict]], n_boot: int = 10000,
                      level: float = 0.95, rng_seed: int = 0) -> dict:
    """Mean success of A minus B (fractions; mean over tasks, then over seeds) with a paired-bootstrap interval.

    Returns ``{mean, ci_low, ci_high, level, n_boot, per_seed: {seed: difference}, per_task: {task: difference
    averaged over seeds}, episodes: paired episodes per method}``.
    """
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if int(n_boot) < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot!r}")
    strata = paired_strata(episodes_a, episodes_b)
    seeds = sorted({s for s, _ in strata})
    rng = np.random.default_rng(rng_seed)
    per_seed, per_task = {}, defaultdict(list)
    boot_S_N = np.zeros((len(seeds), int(n_boot)))
    for i, s in enumerate(seeds):
        tasks = [t for ss, t in strata if ss == s]
        diffs, boot_T_N = [], []
        for t in tasks:
            xa, xb = strata[(s, t)]
            d_E = xa - xb
            diffs.append(d_E.mean())
            per_task[t].append(d_E.mean())
            idx_NE = rng.integers(0, len(d_E), size=(int(n_boot), len(d_E)))
            boot_T_N.append(d_E[idx_NE].mean(axis=1))
        per_seed[s] = float(np.mean(diffs))
        boot_S_N[i] = np.mean(boot_T_N, axis=0)
    boot_N = boot_S_N.mean(axis=0)
    alpha = (1.0 - level) / 2.0
    return {"mean": float(np.mean(list(per_seed.values()))),
            "ci_low": float(np.quantile(boot_N, alpha)), "ci_high": float(np.quantile(boot_N, 1.0 - alpha)),
            "level": float(level), "n_boot": int(n_boot), "per_seed": per_seed,
            "per_task": {t: float(np.mean(v)) for t, v in per_task.items()},
            "episodes": int(sum(len(xa) for xa, _ in strata.values()))}


def per_seed_success(runs: list[dict]) -> dict[str, dict[str, dict]]:
    """``{method: {seed: {"tasks": {task: rate}, "mean": rate, "generalization": {task: rate}}}}`` of run.json
    dicts (the ``compare.json`` layout; seeds as strings, as JSON keys are)."""
    out: dict[str, dict[str, dict]] = defaultdict(dict)
    for r in runs:
        final = r.get("final", {})
        out[r["method"]][str(r["seed"])] = {"tasks": final,
                                             "mean": float(np.mean(list(final.values()))) if final else float("nan"),
                                             "generalization": r.get("generalization", {})}
    return dict(out)


def difference_markdown(diff: dict, a: str, b: str, title: str) -> str:
    """The paired difference as a short markdown section (points of mean success)."""
    pct = 100.0
    lines = [f"## {title}", "",
             f"{a} minus {b}, mean success over the ten tasks, averaged over seeds: **{pct * diff['mean']:+.1f} "
             f"points** ({100 * diff['level']:.0f}% paired-bootstrap interval over episodes "
             f"[{pct * diff['ci_low']:+.1f}, {pct * diff['ci_high']:+.1f}], {diff['n_boot']} resamples, "
             f"{diff['episodes']} paired episodes per method).", "",
             "| seed | difference (points) |", "|---|---|"]
    lines += [f"| {s} | {pct * d:+.1f} |" for s, d in diff["per_seed"].items()]
    lines += ["", "| task | difference (points, mean over seeds) |", "|---|---|"]
    lines += [f"| {t} | {pct * d:+.1f} |" for t, d in diff["per_task"].items()]
    return "\n".join(lines) + "\n"


# the training log's per-head accuracies (``NSactorLoss`` diagnostics, augmented teacher-forced batches) and the
# branch's two signals, in the order the fit table shows them
FIT_KEYS = ("acc_trans_1", "acc_trans_fine_1", "acc_trans_fine", "acc_rot_1", "acc_open", "acc_collide",
            "acc_token", "vns_ratio")


def training_fit(run_dir: str | Path, last: float = 0.1) -> dict[str, float]:
    """Mean of each :data:`FIT_KEYS` scalar over the last ``last`` fraction of a run's logged steps (its CSV logger's
    ``logs``, read by :func:`nsactor.agents.reporting.read_csv_logger`); keys the run did not log are left out."""
    if not 0 < last <= 1:
        raise ValueError(f"last must be a fraction in (0, 1], got {last!r}")
    return fit_through_training(run_dir, (1.0,), last)[1.0]


def fit_through_training(run_dir: str | Path, fractions=(0.25, 0.5, 0.75, 1.0), window: float = 0.1
                         ) -> dict[float, dict[str, float]]:
    """Each :data:`FIT_KEYS` scalar at points of a run's training: ``{f: {key: mean}}``, the mean over the logged
    steps in ``((f - window) * S, f * S]`` of the run's last logged step ``S`` (``f = 1``: :func:`training_fit`)."""
    if not 0 < window <= 1 or any(not 0 < f <= 1 for f in fractions):
        raise ValueError(f"fractions and window must lie in (0, 1], got fractions={list(fractions)}, window={window}")
    series = read_csv_logger(Path(run_dir) / "logs")
    out: dict[float, dict[str, float]] = {float(f): {} for f in fractions}
    for name in FIT_KEYS:
        rows = series.get(f"train/{name}")
        if not rows:
            continue
        last = rows[-1][0]
        for f in out:
            vals = [v for step, v in rows if (f - window) * last < step <= f * last]
            if vals:
                out[f][name] = float(np.mean(vals))
    return out


def trajectory_markdown(trajectories: dict[str, dict[int, dict[float, dict[str, float]]]], title: str,
                        keys=("acc_trans_fine", "acc_rot_1", "acc_token", "vns_ratio"), window: float = 0.1) -> str:
    """``{method: {seed: fit_through_training(...)}}`` as a table: one row per method and point of training, the
    mean over seeds of each of ``keys`` (``-`` where the method does not log it)."""
    lines = [f"## {title}", "", f"Training-log values at fractions of each run's steps (mean over the last "
             f"{100 * window:.0f}% of steps before each point, then over seeds).", "",
             "| method | steps | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for method, per_seed in trajectories.items():
        for f in sorted({f for t in per_seed.values() for f in t}):
            cells = []
            for k in keys:
                values = [t[f][k] for t in per_seed.values() if k in t.get(f, {})]
                cells.append(f"{np.mean(values):.3f}" if values else "-")
            lines.append(f"| {method} | {100 * f:.0f}% | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def fit_curves(run_dirs: dict[str, list[str | Path]], path: str | Path, keys=FIT_KEYS, weight: float = 0.98) -> None:
    """One panel per logged :data:`FIT_KEYS` scalar: per method every seed's EMA-smoothed training log (thin) and
    their mean (bold), so that where the two methods part during training can be seen."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .reporting import smooth

    logs = {m: [read_csv_logger(Path(d) / "logs") for d in dirs] for m, dirs in run_dirs.items()}
    keys = [k for k in keys if any(f"train/{k}" in s for runs in logs.values() for s in runs)]
    if not keys:
        return
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 1.8 * len(keys)), sharex=True, squeeze=False)
    for ax, k in zip(axes[:, 0], keys, strict=True):
        for i, (method, runs) in enumerate(logs.items()):
            color = f"C{i}"
            curves = [(np.array([s for s, _ in r[f"train/{k}"]]), smooth([v for _, v in r[f"train/{k}"]], weight))
                      for r in runs if f"train/{k}" in r]
            for steps, vals in curves:
                ax.plot(steps, vals, lw=0.6, alpha=0.35, color=color)
            if curves:
                n = min(len(v) for _, v in curves)  # seeds log the same steps; the shortest bounds the mean
                ax.plot(curves[0][0][:n], np.mean([v[:n] for _, v in curves], axis=0), lw=1.6, color=color,
                        label=f"{method} ({len(curves)} seeds)")
        ax.set_ylabel(k, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("step")
    fig.suptitle(f"training fit through training (EMA {weight:g})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fit_summary(fits: dict[str, dict[int, dict[str, float]]]) -> dict[str, dict[str, dict]]:
    """``{method: {key: {mean, std, seeds}}}`` over the seeds of ``{method: {seed: training_fit(...)}}``."""
    out: dict[str, dict[str, dict]] = {}
    for method, per_seed in fits.items():
        out[method] = {}
        for key in FIT_KEYS:
            values = [f[key] for f in per_seed.values() if key in f]
            if values:
                out[method][key] = {"mean": float(np.mean(values)), "std": float(np.std(values)),
                                    "seeds": len(values)}
    return out


def fit_markdown(summary: dict[str, dict[str, dict]], title: str, last: float = 0.1) -> str:
    """The fit summary as a markdown table: one row per method, mean +- std over seeds."""
    keys = [k for k in FIT_KEYS if any(k in per for per in summary.values())]
    lines = [f"## {title}", "",
             f"Training-log accuracies (augmented, teacher-forced batches), mean of the last {100 * last:.0f}% of the "
             "logged steps, then mean +- std over seeds; `vns_ratio` is |v_ns| / |v| (the branch's refinement against "
             "the volume it refines).", "",
             "| method | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for method, per in summary.items():
        cells = [f"{per[k]['mean']:.3f} +- {per[k]['std']:.3f}" if k in per else "-" for k in keys]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
