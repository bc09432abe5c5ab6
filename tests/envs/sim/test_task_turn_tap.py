"""turn_tap specifics: RLBench's either-way joint condition, the friction hold and the new-position variant."""

import numpy as np
import pytest
from nsactor.envs import eval_only_tasks, make_env, training_tasks
from nsactor.envs.registry import get_task_class
from nsactor.envs.seeding import episode_seeds


@pytest.fixture(scope="module")
def env():
    e = make_env("turn_tap", cameras=(), nerf_views=0)
    yield e
    e.close()


@pytest.mark.parametrize("variation", [0, 1])
def test_either_direction_past_90_deg_counts_and_only_the_chosen_handle(env, variation):
    env.reset_scene(episode_seeds(3, "turn_tap", 1)[0], variation=variation)
    sim, task = env.sim, env.task
    chosen, other = task.handle_joint(variation), task.handle_joint(1 - variation)
    q0 = sim.initial_joint_qpos[chosen]
    for delta, expected in ((1.6, True), (-1.6, True), (1.5, False), (-1.5, False)):
        sim.set_joint_qpos(chosen, q0 + delta)
        sim.set_joint_qpos(other, sim.initial_joint_qpos[other])
        assert task.success(sim) is expected, delta
    sim.set_joint_qpos(chosen, q0)
    sim.set_joint_qpos(other, sim.initial_joint_qpos[other] + 2.0)
    assert not task.success(sim)


def test_lever_stays_where_it_is_left(env):
    env.reset_scene(0)
    joint = env.task.handle_joint(0)
    env.sim.set_joint_qpos(joint, 1.0)
    env.sim.forward()
    env.executor._step(250)  # 0.5 s
    assert abs(env.sim.joint_qpos(joint) - 1.0) < 0.01


def test_expert_turns_only_the_chosen_handle(env):
    for variation in (0, 1):
        env.reset_scene(episode_seeds(4, "turn_tap", 1)[0], variation=variation)
        for kf in env.expert_plan:
            env.executor.execute(kf)
        turned = {j: abs(env.sim.joint_qpos(j) - env.sim.initial_joint_qpos[j])
                  for j in (env.task.handle_joint(0), env.task.handle_joint(1))}
        assert turned[env.task.handle_joint(variation)] > np.deg2rad(95)
        assert turned[env.task.handle_joint(1 - variation)] < np.deg2rad(2)


def test_new_position_is_eval_only_and_outside_the_training_box():
    train, new = get_task_class("turn_tap"), get_task_class("turn_tap_new_position")
    assert new.eval_only and "turn_tap_new_position" in eval_only_tasks()
    assert "turn_tap_new_position" not in training_tasks()
    (_, (ty0, ty1)), (_, (ny0, ny1)) = train.base_xy_range, new.base_xy_range
    assert ny0 > ty1 or ny1 < ty0  # disjoint y ranges, hence disjoint boxes
    rng = np.random.default_rng(0)
    ys = [new().sample_base_pose(rng)[0][1] for _ in range(200)]
    assert min(ys) >= ny0 and max(ys) <= ny1
    assert new.templates == train.templates and new.num_variations == train.num_variations
