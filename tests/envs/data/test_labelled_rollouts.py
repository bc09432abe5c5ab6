"""Data from the states a policy reaches: DART-perturbed demos and expert-labelled policy rollouts (DAgger).

A perturbed row keeps the expert's clean keyframe as its label; a rollout row's label is the plan's keyframe at
that state's progress; off-plan states are not stored; appending rounds to a dataset survives ``kill -9``; bad
settings are refused with the value named."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch
from fixed_policy import FixedPose
from kill_when import kill_when
from nsactor.envs import keys as K
from nsactor.envs.data import CollectionConfig, PerturbConfig, collect_labelled_rollouts, load_demos, read_metadata
from nsactor.envs.data.collection import record_demo
from nsactor.envs.data.labelled_rollouts import record_labelled_rollout
from nsactor.envs.data.plan import PlanTolerance, perturbable, reference_states
from nsactor.envs.data.storage import DatasetSpec
from nsactor.envs.experts import ExpertPolicy
from nsactor.envs.multitask import MultiTaskEnv
from nsactor.envs.seeding import episode_seeds

ROOT = Path(__file__).resolve().parents[3]
TASKS = ["phone_on_base", "slide_block_to_color_target"]
SPEC = DatasetSpec(("front",), 32, 0, 16, True)


@pytest.fixture(scope="module")
def env():
    e = MultiTaskEnv(TASKS, cameras=("front",), image_size=32, nerf_views=0)
    yield e
    e.close()


def _plan(env, task, seed):
    e = env.task_env(task)
    e.reset_scene(seed)
    return list(e.expert_plan)


class OffsetExpert(ExpertPolicy):
    """The expert with its first keyframe (a free-space approach) 2 cm off: the rollout stays on the plan."""

    def forward(self, td):
        td = super().forward(td)
        if int(td[K.KEYFRAME_INDEX]) == 0:
            td[K.ACTION, K.POSITION] = td[K.ACTION, K.POSITION] + torch.tensor([0.02, -0.01, 0.0])
        return td


def test_perturbed_rows_keep_the_clean_labels_of_the_plan(env):
    noise = PerturbConfig(translation_m=0.01, rotation_deg=3.0)
    task = "phone_on_base"
    seed = episode_seeds(0, task, 1)[0]
    noisy, ok, _, _ = record_demo(env, ExpertPolicy(), task, 0, seed, SPEC, perturb=noise)
    clean, ok_clean, _, _ = record_demo(env, ExpertPolicy(), task, 0, seed, SPEC)
    assert ok and ok_clean and len(noisy) == len(clean)
    plan = _plan(env, task, seed)
    labels = noisy[K.ACTION, K.POSITION]
    torch.testing.assert_close(labels, torch.tensor(np.array([kf.position for kf in plan]), dtype=torch.float32))
    torch.testing.assert_close(labels, clean[K.ACTION, K.POSITION])
    # the observations after perturbed keyframes are not the clean ones: the data show states off the plan
    moved = (noisy[K.EE_POSE][:, :3] - clean[K.EE_POSE][:, :3]).norm(dim=-1)
    eligible = perturbable(reference_states(env.task_env(task), seed), PlanTolerance())
    assert eligible[0] and not eligible[1]  # the approach may be perturbed, the grasp may not
    assert float(moved[1]) > 1e-3  # the row after the noisy approach
    assert float(moved[0]) == 0.0  # the initial state is the scene's


def test_rollout_rows_are_labelled_with_the_plan_keyframe_of_their_progress(env):
    task = "phone_on_base"
    seed = episode_seeds(3, task, 1)[0]
    rows, success, _, _, info = record_labelled_rollout(env, OffsetExpert(), task, 0, seed, SPEC)
    plan = _plan(env, task, seed)
    assert success and info == {"observed": len(plan), "on_plan": len(plan), "replanned": 0}
    torch.testing.assert_close(rows[K.ACTION, K.POSITION], torch.tensor(np.array([kf.position for kf in plan]),
                                                                          dtype=torch.float32))
    assert rows[K.ACTION, K.GRIPPER_OPEN].reshape(-1).tolist() == [kf.gripper_open for kf in plan]
    # the second row is the policy's own (offset) state, not the demo's
    clean, _, _, _ = record_demo(env, ExpertPolicy(), task, 0, seed, SPEC)
    assert float((rows[K.EE_POSE][1, :3] - clean[K.EE_POSE][1, :3]).norm()) > 0.015


class MissThenFollow(ExpertPolicy):
    """Misses the first keyframe (a free-space approach) by 6 cm, then goes to the plan's keyframes one step late:
    the expert's label after the miss is the approach again."""

    def __init__(self, plan):
        super().__init__()
        self.plan = plan

    def forward(self, td):
        k = int(td[K.KEYFRAME_INDEX])
        kf = self.plan[max(k - 1, 0)]
        pos = torch.as_tensor(kf.position, dtype=torch.float32) + (torch.tensor([0.06, 0.0, 0.0]) if k == 0 else 0)
        td.set((K.ACTION, K.POSITION), pos)
        td.set((K.ACTION, K.QUATERNION), torch.as_tensor(kf.quaternion, dtype=torch.float32))
        td.set((K.ACTION, K.GRIPPER_OPEN), torch.tensor([int(kf.gripper_open)]))
        td.set((K.ACTION, K.IGNORE_COLLISIONS), torch.tensor([int(kf.ignore_collisions)]))
        return td


def test_a_missed_free_keyframe_is_labelled_again(env):
    task = "phone_on_base"
    seed = episode_seeds(3, task, 1)[0]
    plan = _plan(env, task, seed)
    rows, success, _, _, info = record_labelled_rollout(env, MissThenFollow(plan), task, 0, seed, SPEC)
    # labels: k_0 at the start, k_0 again after the 6 cm miss, then k_1 .. k_{K-1}
    expected = [plan[0].position] + [kf.position for kf in plan]
    assert success and len(rows) == len(plan) + 1 and info["on_plan"] == len(plan) + 1
    torch.testing.assert_close(rows[K.ACTION, K.POSITION], torch.tensor(np.array(expected), dtype=torch.float32))
    assert float((rows[K.EE_POSE][1, :3] - torch.as_tensor(plan[0].position, dtype=torch.float32)).norm()) > 0.05


def test_off_plan_states_are_not_stored(env):
    task = "phone_on_base"
    seed = episode_seeds(3, task, 1)[0]
    rows, success, _, _, info = record_labelled_rollout(env, FixedPose(), task, 0, seed, SPEC)
    # the initial state is on the plan; the fixed pose is far from every plan pose: off plan, not stored
    assert not success and len(rows) == 1 and info == {"observed": 2, "on_plan": 1, "replanned": 0}
    assert torch.allclose(rows[K.ACTION, K.POSITION][0], torch.tensor(_plan(env, task, seed)[0].position,
                                                                        dtype=torch.float32))


class ShortPushThenReplanned(ExpertPolicy):
    """slide: the plan's approach, its first push stopped halfway (the block is then off the plan), then the
    replanning expert's next keyframe at every state; records the positions it commanded."""

    def __init__(self, env, plan):
        super().__init__()
        self.e, self.plan, self.commanded = env.task_env("slide_block_to_color_target"), plan, []

    def forward(self, td):
        k = int(td[K.KEYFRAME_INDEX])
        if k < 2:
            kf = self.plan[k]
            pos = kf.position if k == 0 else (self.plan[0].position + kf.position) / 2
        else:
            kf = self.e.task.replan(self.e.sim)[0]
            pos = kf.position
        self.commanded.append(np.asarray(pos, dtype=np.float32))
        td.set((K.ACTION, K.POSITION), torch.as_tensor(pos, dtype=torch.float32))
        td.set((K.ACTION, K.QUATERNION), torch.as_tensor(kf.quaternion, dtype=torch.float32))
        td.set((K.ACTION, K.GRIPPER_OPEN), torch.tensor([int(kf.gripper_open)]))
        td.set((K.ACTION, K.IGNORE_COLLISIONS), torch.tensor([int(kf.ignore_collisions)]))
        return td


@pytest.mark.parametrize("replan", [True, False])
def test_off_plan_states_of_a_replanning_expert_are_relabelled(env, replan):
    task = "slide_block_to_color_target"
    seed = episode_seeds(0, task, 1)[0]
    plan = _plan(env, task, seed)
    policy = ShortPushThenReplanned(env, plan)
    rows, success, _, _, info = record_labelled_rollout(env, policy, task, 0, seed, SPEC, replan=replan)
    labels = rows[K.ACTION, K.POSITION]
    # the initial state and the state after the approach are on the plan: the plan's keyframes
    torch.testing.assert_close(labels[:2], torch.tensor(np.array([kf.position for kf in plan[:2]]),
                                                         dtype=torch.float32))
    if replan:
        assert success  # the replanned keyframes finish the push from where the short push left the block
        # every later state (the block halfway, off the plan) carries the replanning expert's keyframe, the one the
        # policy then executed
        n = len(policy.commanded)
        assert info == {"observed": n, "on_plan": 2, "replanned": n - 2} and n > 2 and len(rows) == n
        torch.testing.assert_close(labels[2:], torch.tensor(np.array(policy.commanded[2:])))
        # replan_limit: only the first relabelled state off the plan, then the rollout stops
        rows, _, _, _, info = record_labelled_rollout(env, ShortPushThenReplanned(env, plan), task, 0, seed, SPEC,
                                                      replan=True, replan_limit=1)
        assert len(rows) == 3 and info == {"observed": 3, "on_plan": 2, "replanned": 1}
        torch.testing.assert_close(rows[K.ACTION, K.POSITION], labels[:3])
    else:
        # the rollout stops at the first off-plan state (seen, not stored)
        assert not success and len(rows) == 2 and info == {"observed": 3, "on_plan": 2, "replanned": 0}


_APPEND = """
import sys, time
from nsactor.envs.data import CollectionConfig, collect_labelled_rollouts
from nsactor.envs.experts import ExpertPolicy
cfg = CollectionConfig(tasks={tasks!r}, demos_per_task=2, out={out!r}, workers=1, seed=0, image_size=32, nerf_views=0,
                       progress=False, first_index={first}, round={round})
stats = collect_labelled_rollouts(cfg, ExpertPolicy)
print("ROWS", stats["rows"], stats["on_plan_fraction"])
"""


def _append(out, round_index, first):
    return [sys.executable, "-c", _APPEND.format(tasks=TASKS, out=str(out), first=first, round=round_index)]


def test_appending_rounds_survives_kill_and_resumes(tmp_path):
    out = tmp_path / "dagger"
    subprocess.run(_append(out, 0, 100), cwd=ROOT, check=True, capture_output=True, timeout=300)
    first = read_metadata(out)
    assert len(first.episodes) == 4 and {e.source for e in first.episodes} == {"dagger"}
    proc = subprocess.Popen(_append(out, 1, 102), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    # kill once the second round has committed an episode
    workers = kill_when(proc, lambda: len(read_metadata(out).episodes) > 4, "the round")
    psutil.wait_procs(workers, timeout=15)
    killed = read_metadata(out)
    assert 4 < len(killed.episodes) < 8
    load_demos(out, verify=True)  # what the kill left verifies
    done = subprocess.run(_append(out, 1, 102), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    meta = read_metadata(out)
    assert [(e.task, e.index) for e in meta.episodes[: len(killed.episodes)]] == \
        [(e.task, e.index) for e in killed.episodes]  # nothing committed before the kill was lost
    assert sorted((e.task, e.index, e.round) for e in meta.episodes) == sorted(
        [(t, i, 0) for t in TASKS for i in range(100, 102)] + [(t, i, 1) for t in TASKS for i in range(102, 104)])
    ds = load_demos(out, verify=True)
    assert len(ds) == sum(e.rows for e in meta.episodes)
    assert not os.path.exists(out / "storage.grow")


def test_bad_settings_are_refused_with_the_value_named(tmp_path):
    with pytest.raises(ValueError, match="translation_m=-0.01"):
        PerturbConfig(translation_m=-0.01)
    with pytest.raises(ValueError, match="leaves the workspace"):
        PerturbConfig(translation_m=0.5)
    with pytest.raises(ValueError, match="rotation_deg"):
        PerturbConfig(rotation_deg=-1)
    with pytest.raises(ValueError, match="tcp_m"):
        PlanTolerance(tcp_m=0)
    with pytest.raises(ValueError, match="first_index"):
        collect_labelled_rollouts(CollectionConfig(tasks=TASKS, demos_per_task=1, out=str(tmp_path), first_index=-1),
                                  ExpertPolicy)
    from nsactor.agents.dagger import DaggerConfig

    with pytest.raises(ValueError, match="no training seeds left"):
        DaggerConfig(rounds=3, episodes_per_task=400, seeds_per_task=1000)
    with pytest.raises(ValueError, match="ratio"):
        DaggerConfig(rounds=1, episodes_per_task=1, ratio=1.0)
    with pytest.raises(ValueError, match="replan_limit=-1"):
        DaggerConfig(rounds=1, episodes_per_task=1, replan_limit=-1)


def test_dagger_and_diagnose_share_one_plan_tolerance():
    """DAgger's on-plan rule (``train.dagger``), the recipes' YAML and ``diagnose.py`` (``PlanTolerance()``) agree."""
    from nsactor.agents.dagger import DaggerConfig
    from omegaconf import OmegaConf

    recipes = Path(__file__).resolve().parents[3] / "recipes"
    for name in ("bc_multitask.yaml", "probe.yaml"):
        dagger = OmegaConf.load(recipes / name).train.dagger
        assert (dagger.tcp_m, dagger.tcp_deg) == (PlanTolerance().tcp_m, PlanTolerance().tcp_deg), name
    assert (DaggerConfig().tcp_m, DaggerConfig().tcp_deg) == (PlanTolerance().tcp_m, PlanTolerance().tcp_deg)
