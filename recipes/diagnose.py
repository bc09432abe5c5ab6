"""Closed loop against the recorded demos, keyframe by keyframe: where does a trained policy leave the data?

    python recipes/diagnose.py checkpoint=probe_slide/final.pt tasks=[slide_block_to_color_target] episodes=10
    python recipes/diagnose.py checkpoint=runs/bc_multitask/checkpoints/final.pt tasks=train episodes=3 out=diag

For each of the first ``episodes`` training demos of every task (the scenes the policy was trained on; the dataset
is the checkpoint's own, from its run config, or ``data_dir``: demos collected on other seeds make it a diagnosis on
held-out scenes, e.g. ``python recipes/collect_demos.py tasks=[turn_tap] demos_per_task=10 seed=1000 nerf_views=0
out=DIR`` and ``data_dir=DIR``), the policy runs closed loop on the demo's scene. At
every keyframe step ``k`` it is also run on the demo's *recorded* observation ``k``, and the two are compared:

- the observations: mean absolute RGB difference (of 255), mean depth difference (cm), gripper distance (cm);
- the predictions against the demo's label ``k``: translation error (cm, and per world axis: a shelf's height shows in
  z) and worst-axis rotation error (deg) on the recorded and on the closed-loop observation, gripper and collision
  agreement;
- the demo's label nearest the recorded prediction (``nearest_label_k``, ``nearest_label_cm``): a prediction more
  than 4 cm off that lands nearer another keyframe's target is a step the policy confused with another (per task:
  ``step_confused_fraction`` and the ``"k->j"`` pairs), which precision alone would not explain;
- the nearest target the expert has on the same scene under another variation (``other_variation_cm``): a miss more
  than 4 cm off that lands nearer it than any of the demo's own labels went where another instruction would send the
  expert (per task: ``variation_confused_fraction``), so the instruction was not read; a step confusion at a
  target that another variation shares is counted apart (``step_or_variation_fraction``: either reading holds);
- the recorded observation under the task's other instructions in the training demos (``instruction_swaps`` of
  them): how far the predicted translation moves (``instruction_swap_cm``; 0 cm: the scene alone decides, the
  instruction is ignored);
- per task, ``condition_separation``: the relative difference of two of its instructions' sentence embeddings, of
  the FiLM condition ``MLP(lang, proprio)`` made from them and of the coarse encoder's FiLM parameters (how much of
  what tells the variations apart reaches the encoders);
- the closed-loop state against the expert's plan (``nsactor.envs.data.plan``): on plan or not, and which
  criterion failed first (gripper far from the plan's pose, an object moved, the gripper command).

Writes ``out/diagnose.json`` (per episode and step, and a per-task summary: success, the first off-plan step, mean
errors on recorded vs closed-loop observations) and ``out/diagnose.png`` (translation error per keyframe on the
recorded and the closed-loop observations). The fit of the training rows is the recorded column; what the policy
meets is the closed-loop one: a gap between them is the covariate shift of ``docs/design.md`` section 9.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from nsactor.agents.cli import recipe_main  # noqa: E402
from nsactor.agents.diagnostics import (  # noqa: E402
    condition_separation,
    diagnose_episode,
    summarize,
    training_demos,
)
from nsactor.agents.nsactor import NSactorConfig  # noqa: E402
from nsactor.agents.training import data_settings, dataset_dir, load_policy, load_training_checkpoint  # noqa: E402
from nsactor.envs import make_env, resolve_tasks  # noqa: E402
from nsactor.envs.data import load_demos  # noqa: E402
from nsactor.envs.data.io import atomic_write_json  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402


def make_data(cfg: DictConfig, ckpt: dict, tasks: list[str]):
    """The checkpoint's training demos (``data_dir`` overrides the folder its run config names)."""
    run_cfg = ckpt["run_config"]
    if cfg.data_dir:
        root = Path(cfg.data_dir)
    else:
        data, train = OmegaConf.create(run_cfg["data"]), OmegaConf.create(run_cfg["train"])
        settings = data_settings(data, NSactorConfig.from_dict(ckpt["model_config"]), train)
        n = int(run_cfg["demos_per_task"]) + int(run_cfg.get("val_demos", 0))
        root = dataset_dir(data, resolve_tasks(run_cfg["tasks"]), n, int(data.seed), settings)
    return load_demos(root, tasks=tasks, keyframes_only=True, verify=False)


def plot(episodes: list[dict], path: Path) -> None:
    tasks = sorted({e["task"] for e in episodes})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.5), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        eps = [e for e in episodes if e["task"] == task]
        K_ = max(len([s for s in e["steps"] if "trans_err_closed_cm" in s]) for e in eps)
        for key, label in (("trans_err_recorded_cm", "recorded observation"), ("trans_err_closed_cm", "closed loop")):
            means = [np.mean([e["steps"][k][key] for e in eps if k < len(e["steps"]) and key in e["steps"][k]])
                     for k in range(K_)]
            ax.plot(range(K_), means, marker="o", label=label)
        ax.set_title(task)
        ax.set_xlabel("keyframe step")
        ax.set_ylabel("translation error (cm)")
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


@recipe_main("diagnose")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(int(cfg.threads))
    ckpt = load_training_checkpoint(cfg.checkpoint)
    run_cfg = ckpt["run_config"]
    tasks = resolve_tasks(cfg.tasks if cfg.tasks is not None else run_cfg["tasks"])
    ds = make_data(cfg, ckpt, tasks)
    policy = load_policy(str(cfg.checkpoint))
    data = run_cfg["data"]
    episodes = []
    trained = training_demos(ds.meta.episodes, int(run_cfg["demos_per_task"]))
    instructions = {t: sorted({e.instruction for e in trained if e.task == t}) for t in tasks}
    for task in tasks:
        env = make_env(task, cameras=tuple(data["cameras"]), image_size=int(data["image_size"]), nerf_views=0,
                       max_keyframes=int(cfg.max_keyframes),
                       variations_per_scene=int(ds.meta.collection.get("variations_per_scene", 1)))
        demos = sorted((e for e in trained if e.task == task), key=lambda e: e.index)[: int(cfg.episodes)]
        for ep in demos:  # the task's other instructions in the dataset (at most instruction_swaps, in order)
            swaps = tuple(i for i in instructions[task] if i != ep.instruction)[: int(cfg.get("instruction_swaps", 3))]
            episodes.append(diagnose_episode(policy, env, ds, ep, int(cfg.max_keyframes), swaps))
            print(f"{task} demo {ep.index}: success {episodes[-1]['success']}, off plan at "
                  f"{episodes[-1]['first_off_plan']} ({episodes[-1]['off_plan_because']})")
        env.close()
    out = Path(cfg.out)
    summary = summarize(episodes)
    for task in tasks:  # the FiLM condition's view of the task's instructions (None: one instruction)
        sep = condition_separation(policy, instructions[task])
        if sep is not None and task in summary:
            summary[task]["condition_separation"] = sep
    report = {"checkpoint": str(cfg.checkpoint), "tasks": summary, "episodes": episodes}
    atomic_write_json(out / "diagnose.json", report)
    plot(episodes, out / "diagnose.png")
    for task, s in report["tasks"].items():
        print(f"{task}: success {100 * s['success']:.0f}%, translation error recorded {s['trans_err_recorded_cm']} cm "
              f"vs closed loop {s['trans_err_closed_cm']} cm; off plan at steps {s['off_plan']} "
              f"({s['off_plan_because']})" + (f"; another instruction moves it {s['instruction_swap_cm']} cm, < 1 cm "
                                              f"in {100 * s['instruction_ignored_fraction']:.0f}% of keyframes"
                                              if "instruction_swap_cm" in s else "")
              + (f"; {100 * s['step_confused_fraction']:.0f}% of keyframes predicted at another step's target"
                 if "step_confused_fraction" in s else "")
              + (f", {100 * s['variation_confused_fraction']:.0f}% at another variation's, "
                 f"{100 * s['step_or_variation_fraction']:.0f}% at a target both share"
                 if "variation_confused_fraction" in s else ""))


if __name__ == "__main__":
    main()
