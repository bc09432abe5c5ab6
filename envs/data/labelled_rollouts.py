"""Expert-labelled rollouts (DAgger), a use of the rollout engine: the policy acts, the expert labels the states.

Each worker runs :func:`record_labelled_rollout` on one seeded scene: the states the policy reaches while still on the
expert's plan (``plan.py``) are stored with the plan's keyframe as their label, and, with ``replan``, later states
with the first keyframe of the expert's plan from there. :func:`collect_labelled_rollouts` drives the episodes through
the demo collection's :class:`~nsactor.envs.data.collection.CollectionRun` and appends the rows to the dataset.
"""

from __future__ import annotations

import functools
from dataclasses import replace

from tensordict import TensorDict

from .. import keys as K
from ..env import keyframe_action
from ..multitask import MultiTaskEnv
from .collection import STRING_KEYS, CollectionConfig, reset_task, rows_for_step, run_collection, stored_rows
from .perturbation import PerturbConfig
from .plan import PlanTolerance, advance, on_plan, reference_states, world_state
from .storage import DatasetSpec

__all__ = ["collect_labelled_rollouts", "record_labelled_rollout"]


def record_labelled_rollout(env: MultiTaskEnv, policy, task: str, index: int, seed: int, spec: DatasetSpec,
                            tolerance: PlanTolerance | None = None, max_keyframes: int = 25, replan: bool = False,
                            replan_limit: int = 0):
    """DAgger: the policy acts on one seeded scene, the expert labels the states it reaches.

    The plan is executed once clean to get its reference states (``plan.reference_states``); then the policy runs
    from the same scene. The observation at plan progress ``i`` is stored with the plan's keyframe ``k_i`` as its
    label; after each of the policy's keyframes the progress moves to ``i + 1`` when the world now matches
    ``ref[i + 1]``, stays at ``i`` when it still matches ``ref[i]`` or when the policy missed the free keyframe
    ``k_i`` (``plan.advance``: the label is ``k_i`` again). At the first state off the plan: with ``replan`` and a
    task whose expert plans from the current state (``Task.replan`` is not None there), that state and every later
    one are labelled with the first keyframe of the expert's plan from that state (*relabelled*; at most
    ``replan_limit`` states per episode when it is > 0, the rollout then stops); otherwise, or when
    the replanning expert has no move (the block tipped, say), the state is not stored and the rollout stops. It also
    stops at success, at the episode's end or when the plan is complete. Returns ``(rows, success, variation,
    instruction, {"observed": states seen, "on_plan": states stored with the plan's label, "replanned": states stored
    with a replanned label})``."""
    tolerance = tolerance or PlanTolerance()
    e = env.task_env(task)
    refs = reference_states(e, seed)
    plan = list(e.expert_plan)
    td = reset_task(env, task, seed)
    instruction = str(td.get_non_tensor(K.INSTRUCTION))
    rows: list[TensorDict] = []
    observed, success, repeats, on, relabelled = 0, False, {}, 0, 0
    i = 0 if on_plan(world_state(e), refs[0], tolerance) else None
    while observed < max_keyframes:
        if i is not None:
            if i >= len(plan):
                break
            kf = plan[i]
        else:
            if replan_limit and relabelled >= replan_limit:
                break
            later = e.task.replan(e.sim) if replan else None
            kf = later[0] if later else None
        observed += 1
        if kf is None:
            break  # off plan and no replanned move: seen, not stored
        label = TensorDict(keyframe_action(kf), batch_size=[])
        rows += rows_for_step(td.exclude(*STRING_KEYS), label, None, spec)
        if i is None:
            relabelled += 1
        else:
            on += 1
        out = env.step(policy(td))
        nxt = out["next"]
        if bool(nxt[K.SUCCESS]):
            success = True
            break
        if bool(nxt[K.DONE]):
            break
        if i is not None:
            prev = i
            i = advance(world_state(e), refs, i, repeats.get(i, 0), tolerance)
            if i == prev:
                repeats[i] = repeats.get(i, 0) + 1
        td = nxt  # the next observation, instruction included (step_mdp drops non-tensor keys)
    info = {"observed": observed, "on_plan": on, "replanned": relabelled}
    stored = stored_rows(rows, spec) if rows else None
    return stored, success, int(td[K.VARIATION]), instruction, info


def collect_labelled_rollouts(cfg: CollectionConfig, policy_factory,
                              tolerance: PlanTolerance | None = None, replan: bool = False,
                              replan_limit: int = 0) -> dict:
    """DAgger: run the policy of ``policy_factory`` (picklable) on ``cfg.demos_per_task`` scenes per task, from
    episode index ``cfg.first_index`` on, and append the expert-labelled rows of each episode (on-plan ones; with
    ``replan`` also the relabelled off-plan ones of tasks that can replan, at most ``replan_limit`` per episode when
    > 0) to the dataset at ``cfg.out`` (one atomic commit per episode, ``source="dagger"``, ``round=cfg.round``; a
    killed run resumes). Returns the run stats, with ``on_plan_fraction`` (states stored with the plan's label /
    states seen) and ``replanned`` (rows relabelled)."""
    cfg = replace(cfg, source="dagger", keep_all=True, perturb=PerturbConfig(), variations_per_scene=1)
    stats = run_collection(cfg, policy_factory, functools.partial(record_labelled_rollout, tolerance=tolerance,
                                                            max_keyframes=cfg.max_keyframes, replan=replan,
                                                            replan_limit=replan_limit))
    stats["on_plan_fraction"] = stats["on_plan"] / max(stats["observed"], 1)
    return stats
