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
from nsactor.agents.nsactor import NSactorConfig, NSactorEncoder, PrepareInputs  # noqa: E402
from nsactor.agents.training import data_settings, dataset_dir, load_policy, load_training_checkpoint  # noqa: E402
from nsactor.envs import keys as K  # noqa: E402
from nsactor.envs import make_env, resolve_tasks  # noqa: E402
from nsactor.envs.data import load_demos  # noqa: E402
from nsactor.envs.data.io import atomic_write_json  # noqa: E402
from nsactor.envs.data.plan import PlanTolerance, on_plan, reference_states, same_objects, world_state  # noqa: E402
from nsactor.envs.geometry import quat_to_euler_xyz_deg  # noqa: E402
from nsactor.envs.keys import EPISODE_ID, INSTRUCTION_ID  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tensordict import TensorDict  # noqa: E402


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


def training_demos(episodes, demos_per_task: int) -> list:
    """The expert demos a run trained on: the first ``demos_per_task`` per task (a folder may hold more: a 20-demo
    run's folder reused by a 10-demo one, a probe's held-out demos), so the instruction swaps use only its
    vocabulary."""
    return [e for e in episodes if e.source == "expert" and e.index < demos_per_task]


def _rot_err(a_q: torch.Tensor, b_q: torch.Tensor) -> float:
    d = np.abs((quat_to_euler_xyz_deg(a_q.double().numpy()) - quat_to_euler_xyz_deg(b_q.double().numpy()) + 180.0)
               % 360.0 - 180.0)
    return float(d.max())


def _cm_xyz(d_m: torch.Tensor) -> list[float]:
    return [round(100.0 * float(v), 2) for v in d_m]


def _why_off(state, ref, tol: PlanTolerance) -> str | None:
    if on_plan(state, ref, tol):
        return None
    if state.gripper_open != ref.gripper_open:
        return "gripper command"
    if not same_objects(state, ref, tol):
        return "object moved"
    return "gripper pose"


@torch.no_grad()
def diagnose_episode(policy, env, ds, ep, cfg: DictConfig, other_instructions: tuple[str, ...] = ()) -> dict:
    # by episode id: ``ep.start`` counts rows of the whole dataset, and ``ds`` holds only the selected tasks' rows
    rows = ds.data[ds.data[EPISODE_ID].reshape(-1) == ep.episode_id].clone()
    if len(rows) == 0:
        raise RuntimeError(f"{ds.root}: episode {ep.episode_id} ({ep.task} demo {ep.index}) has no keyframe rows")
    instruction = ds.instructions[int(rows[0][INSTRUCTION_ID])]
    tol = PlanTolerance()
    # variation-paired demos share a scene seed: the demo's variation is the seed's own plus an offset
    offset = (int(ep.variation) - env.scene_variation(ep.seed)) % env.task.num_variations
    refs = reference_states(env, ep.seed, offset)
    td = env.reset(TensorDict({K.EPISODE_SEED: torch.tensor([ep.seed]), K.VARIATION_OFFSET: torch.tensor([offset])},
                              batch_size=[]))
    others_N3 = other_variation_labels(env)  # on the scene just placed, before the policy moves anything
    labels_N3 = rows[K.ACTION][K.POSITION]  # every keyframe's label: which one a recorded prediction lands nearest
    steps, off_at, why = [], None, None
    success = False
    for k in range(int(cfg.max_keyframes)):
        step = {"k": k}
        obs = td.clone()
        state = world_state(env)
        if k < len(refs):
            reason = _why_off(state, refs[k], tol)
            step["on_plan"] = reason is None
            if reason is not None and off_at is None:
                off_at, why = k, reason
        act = policy(obs)[K.ACTION]
        if k < len(rows):
            rec = rows[k].clone()
            rec.set(K.INSTRUCTION, instruction)
            label = rec[K.ACTION].clone()
            rec_act = policy(rec.exclude(K.ACTION))[K.ACTION]
            # the same recorded observation under the task's other instructions: how far the translation moves
            # (0 cm: the prediction ignores the instruction; the scene alone decides)
            shifts = []
            for other in other_instructions:
                if other != instruction:
                    rec.set(K.INSTRUCTION, other)
                    moved = policy(rec.exclude(K.ACTION))[K.ACTION][K.POSITION] - rec_act[K.POSITION]
                    shifts.append(round(100.0 * float(moved.norm()), 2))
            if shifts:
                step["instruction_swap_cm"] = shifts
            cam, rcam = obs[K.CAMERAS, "front"], rec[K.CAMERAS, "front"]
            step |= {
                "rgb_diff": float((cam[K.RGB].float() - rcam[K.RGB].float()).abs().mean()),
                "depth_diff_cm": float(100 * (cam[K.DEPTH].float() - rcam[K.DEPTH].float()).abs().mean()),
                "gripper_dist_cm": float(100 * (obs[K.EE_POSE][:3] - rec[K.EE_POSE][:3].float()).norm()),
                "trans_err_recorded_cm": float(100 * (rec_act[K.POSITION] - label[K.POSITION]).norm()),
                # the demo's label nearest the recorded prediction (its own: k): a miss landing on another step's
                # target is a step confused, not an imprecise fit
                **_nearest_label(rec_act[K.POSITION], labels_N3),
                # the nearest target the expert has on this scene under another variation (another instruction)
                **_nearest_other(rec_act[K.POSITION], others_N3),
                "trans_err_closed_cm": float(100 * (act[K.POSITION] - label[K.POSITION]).norm()),
                # per world axis (z: heights, e.g. a shelf's): which direction the miss has
                "trans_err_recorded_xyz_cm": _cm_xyz(rec_act[K.POSITION] - label[K.POSITION]),
                "trans_err_closed_xyz_cm": _cm_xyz(act[K.POSITION] - label[K.POSITION]),
                "rot_err_recorded_deg": _rot_err(rec_act[K.QUATERNION], label[K.QUATERNION]),
                "rot_err_closed_deg": _rot_err(act[K.QUATERNION], label[K.QUATERNION]),
                "gripper_closed_ok": bool(int(act[K.GRIPPER_OPEN]) == int(label[K.GRIPPER_OPEN])),
                "collision_closed_ok": bool(int(act[K.IGNORE_COLLISIONS]) == int(label[K.IGNORE_COLLISIONS])),
            }
        steps.append(step)
        out = env.step(obs)
        nxt = out["next"]
        if bool(nxt[K.SUCCESS]):
            success = True
            break
        if bool(nxt[K.DONE]):
            break
        td = nxt.clone()
    return {"task": ep.task, "index": ep.index, "seed": ep.seed, "success": success, "keyframes": len(steps),
            "demo_keyframes": len(rows), "first_off_plan": off_at, "off_plan_because": why, "steps": steps}


def summarize(episodes: list[dict]) -> dict:
    out = {}
    for task in sorted({e["task"] for e in episodes}):
        eps = [e for e in episodes if e["task"] == task]
        paired = [s for e in eps for s in e["steps"] if "trans_err_closed_cm" in s]
        first_steps = [s for e in eps for s in e["steps"][:1] if "trans_err_closed_cm" in s]

        def mean(key, items=paired):
            return round(float(np.mean([s[key] for s in items])), 3) if items else None

        out[task] = {
            "success": sum(e["success"] for e in eps) / len(eps), "episodes": len(eps),
            "off_plan": {str(k): sum(e["first_off_plan"] == k for e in eps) for k in
                         sorted({e["first_off_plan"] for e in eps if e["first_off_plan"] is not None})},
            "off_plan_because": {r: sum(e["off_plan_because"] == r for e in eps) for r in
                                 sorted({e["off_plan_because"] for e in eps if e["off_plan_because"]})},
            "trans_err_recorded_cm": mean("trans_err_recorded_cm"), "trans_err_closed_cm": mean("trans_err_closed_cm"),
            "rot_err_recorded_deg": mean("rot_err_recorded_deg"), "rot_err_closed_deg": mean("rot_err_closed_deg"),
            # the recorded observations under another instruction of the task (the dataset's): mean move of the
            # translation, and the fraction of (keyframe, instruction) pairs where it moved less than 1 cm
            **_swap_summary([s for s in paired if "instruction_swap_cm" in s]),
            # the recorded keyframes whose prediction is > CONFUSION_CM off and nearest another step's label
            # ("k->j": keyframe k predicted at step j's target)
            **_confusion_summary(paired),
            "first_step_trans_err_closed_cm": mean("trans_err_closed_cm", first_steps),
            "gripper_dist_cm": mean("gripper_dist_cm"),
        }
    return out


@torch.no_grad()
def condition_separation(policy, instructions: list[str]) -> dict | None:
    """How much of the difference between two instructions survives into the encoders' FiLM condition: the relative
    difference ``|a - b| / mean(|a|, |b|)`` of the sentence embeddings, of ``cond = MLP(lang, proprio)`` and of the
    coarse encoder's FiLM parameters, for the first two instructions (proprio: open gripper at time -1); with
    ``lang_norm="whiten"`` also of the whitened embedding the layers read."""
    nets = [m for m in policy.modules() if isinstance(m, NSactorEncoder)]
    prepare = [m for m in policy.modules() if isinstance(m, PrepareInputs) and m.language_encoder is not None]
    if len(instructions) < 2 or not nets or not prepare or getattr(nets[0], "cond", None) is None:
        return None
    net, enc = nets[0], prepare[0].language_encoder
    lang = torch.as_tensor(enc.encode(list(instructions[:2]))).float()
    proprio = torch.tensor([[1.0, 0.04, 0.04, -1.0]]).expand(2, 4)
    read = net.language(lang)  # what the layers read

    def rel(x):
        return round(float((x[0] - x[1]).norm() / (0.5 * (x[0].norm() + x[1].norm())).clamp_min(1e-12)), 3)

    cond = net.cond(torch.cat([read, net.proprio_enc(proprio)], dim=-1))  # with the time code, if the model has one
    out = {"instructions": list(instructions[:2]), "embedding": rel(lang), "condition": rel(cond)}
    if net.cfg.lang_norm == "whiten":
        out["whitened"] = rel(read)
    if getattr(net.unet, "film", None) is not None:
        out["film"] = rel(net.unet.film(cond))
    return out


def other_variation_labels(env) -> torch.Tensor | None:
    """The expert's keyframe positions ``[M, 3]`` on the scene ``env`` has placed, under every variation of the task
    but the episode's own (``Env.expert_plan_under``); None for a task with one variation.

    Not from a reset to the demo's seed under another variation offset: a reset places the scene anew until *that*
    variation's plan is feasible, so its layout can differ from the demo's (a miss on another variation's target,
    e.g. slide's blue third push start, which is yellow's first, then read as 8-13 cm away from it)."""
    positions = [np.asarray(kf.position, dtype=np.float32) for v in range(env.task.num_variations)
                 if v != env.variation for kf in env.expert_plan_under(v)]
    return torch.from_numpy(np.stack(positions)) if positions else None


def _nearest_other(position_3: torch.Tensor, others_N3: torch.Tensor | None) -> dict:
    if others_N3 is None:
        return {}
    return {"other_variation_cm": round(float(100.0 * (others_N3 - position_3.float()).norm(dim=-1).min()), 2)}


def _nearest_label(position_3: torch.Tensor, labels_N3: torch.Tensor) -> dict:
    dist_N = 100.0 * (labels_N3.float() - position_3.float()).norm(dim=-1)
    j = int(dist_N.argmin())
    return {"nearest_label_k": j, "nearest_label_cm": round(float(dist_N[j]), 2)}


# a recorded prediction this far (cm) from its own label, and nearer another keyframe's label of the same demo, counts
# as a confused step (4 cm: more than one fine voxel's diagonal, 2 cm voxels; measured misses are 20-40 cm)
CONFUSION_CM = 4.0
# another step's label and another variation's target this close (cm) to each other are one target for the diagnosis
SHARED_CM = 0.5


def _confusion_summary(steps: list[dict]) -> dict:
    rec = [s for s in steps if "nearest_label_k" in s]
    if not rec:
        return {}
    confused = [s for s in rec if s["trans_err_recorded_cm"] > CONFUSION_CM and s["nearest_label_k"] != s["k"]]
    # a miss landing nearer a target of another variation of the scene than any of the demo's own: the policy went
    # where another instruction sends the expert (turn_tap's other handle, 26 cm away, measured)
    other = [s for s in rec if s["trans_err_recorded_cm"] > CONFUSION_CM
             and s.get("other_variation_cm", float("inf")) < s["nearest_label_cm"]]
    # a step confusion at a target another variation shares (slide's blue and yellow paths share two push starts):
    # both readings hold, so the ties are counted apart (strict "<" above leaves them to the step reading)
    shared = [s for s in confused
              if abs(s.get("other_variation_cm", float("inf")) - s["nearest_label_cm"]) <= SHARED_CM]
    return {"step_confused_fraction": round(len(confused) / len(rec), 3),
            "step_confused": sorted(f"{s['k']}->{s['nearest_label_k']}" for s in confused),
            **({"variation_confused_fraction": round(len(other) / len(rec), 3),
                "step_or_variation_fraction": round(len(shared) / len(rec), 3)}
               if any("other_variation_cm" in s for s in rec) else {})}


def _swap_summary(steps: list[dict]) -> dict:
    shifts = [v for s in steps for v in s["instruction_swap_cm"]]
    if not shifts:
        return {}
    return {"instruction_swap_cm": round(float(np.mean(shifts)), 3),
            "instruction_ignored_fraction": round(float(np.mean([v < 1.0 for v in shifts])), 3)}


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
            episodes.append(diagnose_episode(policy, env, ds, ep, cfg, swaps))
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
