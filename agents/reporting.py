"""Result tables in the paper's layout (Tables I-III), a per-task bar chart and training curves.

A *run* is one seed of one method: ``{"method", "seed", "final": {task: rate}, "history": [{"step", "tasks":
{task: rate}}], "generalization": {task: rate}, "demos_per_task", "steps", "episodes_per_task",
"generalization_episodes"}``. Table I uses the final checkpoint, Table II the best evaluated checkpoint per task
(RLBench papers do both; the rule is stated under each table), Table III the final checkpoint on the unseen
variants. Means and standard deviations are over seeds (population std, as +-0.0 for a single seed).
"""

from __future__ import annotations

import contextlib
import csv
import os
from collections import defaultdict
from pathlib import Path

import numpy as np
from torchrl.record.loggers import Logger, get_logger
from torchrl.record.loggers.csv import CSVExperiment, CSVLogger

# (registered task, column label of the paper's Table I)
TABLE_COLUMNS = (
    ("turn_tap", "turn tap"),
    ("reach_and_drag", "drag stick"),
    ("open_fridge", "open fridge"),
    ("put_item_in_drawer", "put in drawer"),
    ("sweep_to_dustpan_of_size", "sweep to dustpan"),
    ("meat_off_grill", "meat off grill"),
    ("phone_on_base", "phone on base"),
    ("place_wine_at_rack_location", "place wine"),
    ("slide_block_to_color_target", "slide block"),
    ("put_money_in_safe", "put in safe"),
)
GENERALIZATION_COLUMNS = (
    ("reach_and_drag_distractor", "drag (D)"),
    ("slide_block_large", "slide (L)"),
    ("slide_block_small", "slide (S)"),
    ("turn_tap_new_position", "turn (N)"),
)


def _cell(values: list[float]) -> str:
    if not values:
        return "-"
    v = 100.0 * np.asarray(values, dtype=np.float64)
    return f"{v.mean():.1f}±{v.std():.1f}"


def _table(runs_by_method: dict[str, list[dict]], columns, pick) -> list[str]:
    present = [(t, label) for t, label in columns if any(t in pick(r) for rs in runs_by_method.values() for r in rs)]
    if not present:
        return ["(no tasks of this table were evaluated)"]
    header = "| Method | " + " | ".join(label for _, label in present) + " | Average |"
    lines = [header, "|" + "---|" * (len(present) + 2)]
    for method, runs in runs_by_method.items():
        cells = []
        for t, _ in present:
            cells.append(_cell([pick(r)[t] for r in runs if t in pick(r)]))
        per_seed_avg = [np.mean([pick(r)[t] for t, _ in present if t in pick(r)]) for r in runs
                        if any(t in pick(r) for t, _ in present)]
        avg = _cell(per_seed_avg) if per_seed_avg else "-"
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {avg} |")
    return lines


def _best(run: dict) -> dict[str, float]:
    best: dict[str, float] = defaultdict(float)
    for point in run.get("history", []):
        for t, v in point["tasks"].items():
            best[t] = max(best[t], v)
    for t, v in run.get("final", {}).items():
        best[t] = max(best[t], v)
    return dict(best)


def results_markdown(runs: list[dict], title: str = "NSactor results") -> str:
    by_method: dict[str, list[dict]] = defaultdict(list)
    for r in runs:
        by_method[r["method"]].append(r)
    r0 = runs[0]
    seeds = sorted({r["seed"] for r in runs})
    steps = {r["method"]: r["steps"] for r in runs}
    steps_text = (f"{r0['steps']} training steps" if len(set(steps.values())) == 1 else
                  "training steps " + ", ".join(f"{m} {n}" for m, n in steps.items()))
    setup = (f"{r0['demos_per_task']} demos per task, {steps_text}, seeds {seeds} "
             f"({len(seeds)} seed{'s' if len(seeds) > 1 else ''}), success rates in % as mean±std over seeds")
    # compare.py: a run's final per-task rates averaged over the evaluation seeds it has (``eval_seeds``)
    eval_seeds = {tuple(r.get("eval_seeds") or ()) for r in runs}
    if len(eval_seeds) == 1 and len(next(iter(eval_seeds))) > 1:
        pooled = f", on each of evaluation seeds {list(next(iter(eval_seeds)))} (their mean; Table III on the first)"
    elif any(len(e) > 1 for e in eval_seeds):
        pooled = ", on the evaluation seeds each run has (their mean; Table III on the first)"
    else:
        pooled = ""
    out = [f"# {title}", ""]
    out += ["## Table I: multi-task performance (final checkpoint)", "",
            f"{setup}; {r0['episodes_per_task']} evaluation episodes per task and seed{pooled}, fixed episode seeds.",
            ""]
    out += _table(by_method, TABLE_COLUMNS, lambda r: r.get("final", {}))
    out += ["", "## Table II: best checkpoint per task", "",
            f"{setup}; per task, the best of the checkpoints evaluated during training "
            f"({r0['episodes_per_task']} episodes each for the final one; intermediate evaluations may use fewer, "
            "see the run's eval history).", ""]
    out += _table(by_method, TABLE_COLUMNS, _best)
    out += ["", "## Table III: generalization to unseen variations (final checkpoint)", "",
            f"{setup}; {r0.get('generalization_episodes', 0)} episodes per variant and seed; these tasks are never "
            "used for training (D: extra distractor, L: larger block, S: smaller block, N: new tap position).", ""]
    out += _table(by_method, GENERALIZATION_COLUMNS, lambda r: r.get("generalization", {}))
    out += ["", "Numbers are from our MuJoCo rebuild of the RLBench tasks, not from RLBench itself, so they are not "
            "directly comparable with the paper's PerAct/GNFactor/DNAct rows.", ""]
    return "\n".join(out)


def bar_chart(runs: list[dict], path: str | Path) -> None:
    """Per-task final success (mean and std over seeds), one bar group per task, one bar per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_method: dict[str, list[dict]] = defaultdict(list)
    for r in runs:
        by_method[r["method"]].append(r)
    tasks = [(t, label) for t, label in TABLE_COLUMNS + GENERALIZATION_COLUMNS
             if any(t in r.get("final", {}) or t in r.get("generalization", {}) for r in runs)]
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(tasks)), 4))
    width = 0.8 / max(len(by_method), 1)
    for k, (method, rs) in enumerate(by_method.items()):
        means, stds = [], []
        for t, _ in tasks:
            vals = [100 * (r.get("final", {}) | r.get("generalization", {}))[t] for r in rs
                    if t in (r.get("final", {}) | r.get("generalization", {}))]
            means.append(np.mean(vals) if vals else 0.0)
            stds.append(np.std(vals) if vals else 0.0)
        x = np.arange(len(tasks)) + k * width
        ax.bar(x, means, width, yerr=stds, capsize=2, label=method)
    ax.set_xticks(np.arange(len(tasks)) + width * (len(by_method) - 1) / 2)
    ax.set_xticklabels([label for _, label in tasks], rotation=35, ha="right")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.legend()
    ax.set_title("per-task success (final checkpoint)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def with_end_point(points: list[dict], end: dict) -> list[dict]:
    """The curve with ``end`` as its last point, replacing any earlier point of the same checkpoint (a finished run
    resumed evaluates its final checkpoint again: the point is replaced, not added)."""
    return [p for p in points if p["checkpoint"] != end["checkpoint"]] + [end]


def curve_markdown(points: list[dict]) -> str:
    """The success-against-training-minutes table: one row per point (mean over its seeds, each seed, per task)."""
    if not points:
        return ""
    seeds = list(points[0]["seeds"])
    tasks = [t for t, _ in TABLE_COLUMNS + GENERALIZATION_COLUMNS if t in points[0]["seeds"][seeds[0]]["tasks"]]
    tasks += [t for t in points[0]["seeds"][seeds[0]]["tasks"] if t not in tasks]
    labels = dict(TABLE_COLUMNS + GENERALIZATION_COLUMNS)
    head = ["training minutes", "step", "mean"] + [f"seed {s}" for s in seeds] + [labels.get(t, t) for t in tasks]
    out = ["", "## Success against training minutes (mean over the evaluation seeds, %)", "",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in points:
        per_task = [100 * np.mean([p["seeds"][s]["tasks"][t] for s in seeds]) for t in tasks]
        cells = [f"{p['minutes']:.0f}", str(p["step"]), f"**{100 * p['mean_success']:.1f}**"]
        cells += [f"{100 * p['seeds'][s]['mean_success']:.1f}" for s in seeds] + [f"{v:.0f}" for v in per_task]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def success_curve(points: list[dict], path: str | Path) -> None:
    """Mean success against training minutes: one marker per evaluation seed, the line through their mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    minutes = [p["minutes"] for p in points]
    for seed in points[0]["seeds"]:
        ax.plot(minutes, [100 * p["seeds"][seed]["mean_success"] for p in points], ls="none", marker="o", ms=4,
                alpha=0.6, label=f"evaluation seed {seed}")
    ax.plot(minutes, [100 * p["mean_success"] for p in points], lw=1.8, marker="s", color="k", label="mean")
    for m, p in zip(minutes, points, strict=True):
        ax.annotate(f"{100 * p['mean_success']:.1f}", (m, 100 * p["mean_success"]), textcoords="offset points",
                    xytext=(0, 6), ha="center", fontsize=8)
    ax.set_xlabel("training minutes (the training clock; evaluations excluded)")
    ax.set_ylabel("mean success over the tasks (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


SCALARS_FILE = "scalars.csv"  # one per logger experiment (``<log_dir>/<exp_name>/scalars.csv``)
SCALARS_HEADER = ("step", "name", "value")


def _ends_mid_line(path: str) -> bool:
    with open(path, "rb") as fh:
        fh.seek(-1, os.SEEK_END)
        return fh.read(1) != b"\n"


class ScalarsCSVExperiment(CSVExperiment):
    """TorchRL's ``CSVExperiment`` with every scalar appended to one ``scalars.csv`` of ``step,name,value`` rows
    (long format) instead of one ``scalars/<name>.csv`` per scalar; texts and videos as TorchRL writes them."""

    def __init__(self, log_dir: str, **kwargs):
        super().__init__(log_dir, **kwargs)
        with contextlib.suppress(OSError):  # TorchRL makes the per-scalar folder; it stays empty here
            os.rmdir(os.path.join(log_dir, "scalars"))
        self.scalars_path = os.path.join(log_dir, SCALARS_FILE)
        self.scalars_file = None

    def add_scalar(self, name: str, value: float, global_step: int | None = None):
        if global_step is None:
            global_step = len(self.scalars[name])
        value = float(value)
        self.scalars[name].append((global_step, value))
        if self.scalars_file is None:  # appended to: a resumed run continues its file
            new = not os.path.isfile(self.scalars_path) or os.path.getsize(self.scalars_path) == 0
            # in ``files``, which TorchRL's experiment closes when it goes
            self.scalars_file = open(self.scalars_path, "a", newline="")
            self.files[self.scalars_path] = self.scalars_file
            if new:
                csv.writer(self.scalars_file).writerow(SCALARS_HEADER)
            elif _ends_mid_line(self.scalars_path):  # a run killed mid-write: its cut row stays on a line of its own
                self.scalars_file.write("\n")
        csv.writer(self.scalars_file).writerow((global_step, name, value))
        self.scalars_file.flush()


class ScalarsCSVLogger(CSVLogger):
    """TorchRL's ``CSVLogger`` writing one ``scalars.csv`` per run (:class:`ScalarsCSVExperiment`)."""

    def _create_experiment(self) -> ScalarsCSVExperiment:
        return ScalarsCSVExperiment(str(os.path.join(self.log_dir, self.exp_name)), video_format=self.video_format,
                                    video_fps=self.video_fps)


def make_logger(backend: str | None, log_dir: str | Path, experiment_name: str, **kwargs) -> Logger | None:
    """TorchRL's ``get_logger``, with ``csv`` as :class:`ScalarsCSVLogger` (``None`` for an empty backend)."""
    if backend == "csv":
        return ScalarsCSVLogger(exp_name=experiment_name, log_dir=str(log_dir))
    return get_logger(backend, logger_name=str(log_dir), experiment_name=experiment_name, **kwargs)


def read_csv_logger(log_dir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """The scalars under ``log_dir`` by name (e.g. ``train/loss_trans``), each as ``(step, value)`` rows sorted by
    step: from :class:`ScalarsCSVLogger`'s ``scalars.csv`` files (``step,name,value``), and from the per-scalar
    ``scalars/<name>.csv`` files (``step,value``) that TorchRL's own ``CSVLogger`` writes. Rows that do not parse
    (a header, a line cut by a kill) are skipped."""
    rows: dict[str, list[tuple[int, float]]] = defaultdict(list)

    def parse(step: str, value: str) -> tuple[int, float] | None:
        try:
            return int(float(step)), float(value)
        except ValueError:
            return None

    for f in sorted(Path(log_dir).rglob("*.csv")):
        parts = f.with_suffix("").parts
        with open(f, newline="") as fh:
            if f.name == SCALARS_FILE:
                for row in csv.reader(fh):
                    if len(row) == 3 and (r := parse(row[0], row[2])) is not None:
                        rows[row[1]].append(r)
            else:
                name = "/".join(parts[parts.index("scalars") + 1:]) if "scalars" in parts else f.stem
                for row in csv.reader(fh):
                    if len(row) >= 2 and (r := parse(row[0], row[1])) is not None:
                        rows[name].append(r)
    return {name: sorted(r) for name, r in sorted(rows.items()) if r}


def smooth(values, weight: float = 0.9) -> np.ndarray:
    """The bias-corrected exponential moving average of ``values`` (TensorBoard's smoothing): point ``i`` is the
    mean of ``values[:i + 1]`` weighted ``weight ** age``, so the curve starts at the first value, not at 0, and a
    constant stays that constant. ``weight`` 0 gives the values back."""
    if not 0 <= weight < 1:
        raise ValueError(f"weight must be in [0, 1), got {weight!r}")
    out = np.empty(len(values), dtype=np.float64)
    mean, norm = 0.0, 0.0
    for i, v in enumerate(np.asarray(values, dtype=np.float64)):
        mean = weight * mean + (1.0 - weight) * v
        norm = weight * norm + (1.0 - weight)
        out[i] = mean / norm
    return out


SMOOTH_MIN_POINTS = 10  # shorter series (the few evaluations) are drawn as they are


def training_curves(series: dict[str, list[tuple[int, float]]], path: str | Path, keys: list[str] | None = None,
                    title: str = "training", weight: float = 0.9) -> None:
    """One panel per scalar: the logged per-batch values faint, their :func:`smooth` curve bold over them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in (keys or sorted(series)) if k in series]
    if not keys:
        return
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 1.9 * len(keys)), sharex=True, squeeze=False)
    for ax, k in zip(axes[:, 0], keys, strict=True):
        steps, vals = zip(*series[k], strict=True)
        if len(vals) >= SMOOTH_MIN_POINTS:
            raw = ax.plot(steps, vals, lw=0.6, alpha=0.3, label="per batch")[0]
            ax.plot(steps, smooth(vals, weight), lw=1.6, color=raw.get_color(), label=f"EMA {weight:g}")
        else:
            ax.plot(steps, vals, lw=1, marker="o", ms=3)
        ax.set_ylabel(k.split("/")[-1], fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("step")
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
