"""What a trained policy gets right and where it leaves the data: per-head accuracy on demo rows (training or
held-out), where the next-scale branch's signal goes, and the keyframe-by-keyframe closed-loop diagnosis that
``recipes/diagnose.py`` runs (its fields are described there)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from nsactor.envs import keys as K
from nsactor.envs.data import DatasetError, load_demos
from nsactor.envs.data.plan import PlanTolerance, on_plan, reference_states, same_objects, world_state
from nsactor.envs.geometry import grasp_twin, quat_angle_deg, quat_to_euler_xyz_deg
from nsactor.envs.keys import EPISODE_ID, INSTRUCTION_ID
from tensordict import TensorDict

from . import keys as A
from .nsactor import NSactorActor, NSactorEncoder, PrepareInputs


def heldout_accuracy(actor: NSactorActor, root: Path, tasks: list[str], demos_per_task: int,
                     heldout_demos: int) -> dict:
    """:func:`action_accuracy` on the keyframes of the episodes after the training split (per-task indices
    ``demos_per_task .. demos_per_task + heldout_demos - 1``): what an imported dataset reports where the closed loop
    cannot run."""
    if heldout_demos <= 0:
        return {"rows": 0, "note": "eval.heldout_demos is 0"}
    try:
        rows = load_demos(root, tasks=tasks, keyframes_only=True, verify=False,
                          episodes=range(demos_per_task, demos_per_task + heldout_demos))
    except DatasetError:
        return {"rows": 0, "note": f"no held-out episodes: {root} holds only the {demos_per_task} training "
                                   f"episodes per task"}
    return action_accuracy(actor, rows)


@torch.no_grad()
def branch_signal(actor: NSactorActor, dataset, other_instructions: list[str], batch_size: int = 16) -> dict:
    """On every row of ``dataset`` (unaugmented, greedy, no teacher forcing): the size of the branch's refinement
    against the encoder's volume (``|v_ns| / |v|``), the transformer's token accuracy on the observation's own token
    pyramid, and how much ``v_ns``, ``v`` and the chosen action change when the row's instruction is replaced by each
    of ``other_instructions`` (relative L2 change of the volumes; the fraction of rows whose translation voxel, rotation
    bins or gripper change). A branch that reads the instruction changes ``v_ns`` more than the FiLM-conditioned
    encoder changes ``v``."""
    if actor.cfg.predictor != "var":
        raise ValueError(f"branch_signal needs predictor='var', the actor has {actor.cfg.predictor!r}")
    was_training = actor.training
    actor.eval()
    qnet = actor.q_network  # its intermediate outputs kept (the actor drops them at inference)
    data, names = dataset.data, dataset.instructions
    ratios, token_hits, rows = [], [], 0
    change = {t: {"v_ns": [], "v": [], "trans": [], "rot": [], "open": []} for t in other_instructions}

    def run(b, texts):
        b = b.exclude(K.ACTION, A.LANG_EMBEDDING).clone()
        b.set(K.INSTRUCTION, texts)
        return qnet(b)

    for i in range(0, len(data), batch_size):
        b = data[i:i + batch_size]
        own = [names[j] for j in b.get(INSTRUCTION_ID).reshape(-1).tolist()]
        out = run(b, own)
        v, v_ns = out.get(A.VOLUME).flatten(1), out.get(A.VOLUME_NS).flatten(1)  # the volume v_ns refines
        ratios.append(v_ns.norm(dim=-1) / v.norm(dim=-1).clamp_min(1e-12))
        token_hits.append((out.get(A.TOKEN_LOGITS).argmax(-1) == out.get(A.TOKEN_TARGETS)).float().mean(-1))
        rows += len(own)
        key = A.Q_TRANS_FINE if A.Q_TRANS_FINE in out.keys() else A.Q_TRANS
        for t in other_instructions:
            alt = run(b, [t] * len(own))
            for name, vol in (("v_ns", A.VOLUME_NS), ("v", A.VOLUME)):
                a, o = alt.get(vol).flatten(1), out.get(vol).flatten(1)
                change[t][name].append((a - o).norm(dim=-1) / o.norm(dim=-1).clamp_min(1e-12))
            change[t]["trans"].append((alt.get(key).flatten(1).argmax(-1) != out.get(key).flatten(1).argmax(-1))
                                      .float())
            change[t]["rot"].append((alt.get(A.Q_ROT).argmax(-1) != out.get(A.Q_ROT).argmax(-1)).any(-1).float())
            change[t]["open"].append((alt.get(A.Q_OPEN).argmax(-1) != out.get(A.Q_OPEN).argmax(-1)).float())
    actor.train(was_training)
    return {"rows": rows, "vns_ratio": round(float(torch.cat(ratios).mean()), 4),
            "token_accuracy": round(float(torch.cat(token_hits).mean()), 4),
            "instruction_change": {t: {k: round(float(torch.cat(v).mean()), 4) for k, v in c.items()}
                                   for t, c in change.items()}}


@torch.no_grad()
def action_accuracy(actor: NSactorActor, dataset, batch_size: int = 32) -> dict:
    """Per-head accuracy of the actor's greedy actions on every row of ``dataset`` (unaugmented), overall and per
    task: translation within 1 cm and 2 cm of the label position, rotation within 5 and 10 degrees on every Euler
    axis (the label's continuous angles against the predicted bin centres, wrapped), gripper and collision."""
    was_training = actor.training
    actor.eval()
    data, names = dataset.data, dataset.instructions
    rows = []
    for i in range(0, len(data), batch_size):
        b = data[i:i + batch_size].clone()
        b.set(K.INSTRUCTION, [names[j] for j in b.get(INSTRUCTION_ID).reshape(-1).tolist()])
        labels = b.get(K.ACTION).clone()
        out = actor(b.exclude(K.ACTION))
        err = (out[K.ACTION, K.POSITION] - labels[K.POSITION]).norm(dim=-1)
        pred_e = quat_to_euler_xyz_deg(out[K.ACTION, K.QUATERNION].numpy())
        true_e = quat_to_euler_xyz_deg(labels[K.QUATERNION].numpy())
        d = np.abs((pred_e - true_e + 180.0) % 360.0 - 180.0).max(-1)
        rows.append(torch.stack([
            err <= 0.01, err <= 0.02, torch.from_numpy(d <= 5.0), torch.from_numpy(d <= 10.0),
            out[K.ACTION, K.GRIPPER_OPEN].reshape(-1) == labels[K.GRIPPER_OPEN].reshape(-1),
            out[K.ACTION, K.IGNORE_COLLISIONS].reshape(-1) == labels[K.IGNORE_COLLISIONS].reshape(-1),
        ], -1).float())
    actor.train(was_training)
    hits = torch.cat(rows)
    keys = ("trans_1cm", "trans_2cm", "rot_5deg", "rot_10deg", "gripper", "collision")

    def summary(mask):
        return {k: round(float(v), 4) for k, v in zip(keys, hits[mask].mean(0), strict=True)} | {
            "rows": int(mask.sum())}

    task_ids = data.get(K.TASK_ID).reshape(-1)
    names_by_id = dataset.task_names
    per_task = {names_by_id[int(t)]: summary(task_ids == t) for t in torch.unique(task_ids)}
    return summary(torch.ones(len(hits), dtype=torch.bool)) | {"tasks": per_task}


def training_demos(episodes, demos_per_task: int) -> list:
    """The expert demos a run trained on: the first ``demos_per_task`` per task (a folder may hold more: a 20-demo
    run's folder reused by a 10-demo one, a probe's held-out demos), so the instruction swaps use only its
    vocabulary."""
    return [e for e in episodes if e.source == "expert" and e.index < demos_per_task]


def _rot_err(a_q: torch.Tensor, b_q: torch.Tensor) -> float:
    d = np.abs((quat_to_euler_xyz_deg(a_q.double().numpy()) - quat_to_euler_xyz_deg(b_q.double().numpy()) + 180.0)
               % 360.0 - 180.0)
    return float(d.max())


def grasp_rot_err(a_q: torch.Tensor, b_q: torch.Tensor) -> float:
    """Degrees between two TCP orientations up to the parallel-jaw symmetry: the geodesic angle to ``b_q`` or to
    ``b_q`` turned pi about the tool axis, whichever is smaller. A label at yaw 88 and a prediction at -88 are 4
    degrees apart as grasps (176 as Euler angles): the canonical grasp's fold at +-90 degrees puts them there."""
    a, b = a_q.double().numpy(), b_q.double().numpy()
    return float(min(quat_angle_deg(a, b), quat_angle_deg(a, grasp_twin(b))))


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
def diagnose_episode(policy, env, ds, ep, max_keyframes: int, other_instructions: tuple[str, ...] = ()) -> dict:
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
    for k in range(int(max_keyframes)):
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
                # the same up to the gripper's symmetry: a grasp on the other side of the canonical fold is not a miss
                "grasp_rot_err_recorded_deg": grasp_rot_err(rec_act[K.QUATERNION], label[K.QUATERNION]),
                "grasp_rot_err_closed_deg": grasp_rot_err(act[K.QUATERNION], label[K.QUATERNION]),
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
            "grasp_rot_err_recorded_deg": mean("grasp_rot_err_recorded_deg"),
            "grasp_rot_err_closed_deg": mean("grasp_rot_err_closed_deg"),
            # the recorded observations under another instruction of the task (the dataset's): mean move of the
            # translation, and the fraction of (keyframe, instruction) pairs where it moved less than 1 cm
            **swap_summary([s for s in paired if "instruction_swap_cm" in s]),
            # the recorded keyframes whose prediction is > CONFUSION_CM off and nearest another step's label
            # ("k->j": keyframe k predicted at step j's target)
            **confusion_summary(paired),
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


def confusion_summary(steps: list[dict]) -> dict:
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


def swap_summary(steps: list[dict]) -> dict:
    shifts = [v for s in steps for v in s["instruction_swap_cm"]]
    if not shifts:
        return {}
    return {"instruction_swap_cm": round(float(np.mean(shifts)), 3),
            "instruction_ignored_fraction": round(float(np.mean([v < 1.0 for v in shifts])), 3)}
