"""Task contracts over every registered task: success semantics, variations, instructions, determinism."""

import numpy as np
import pytest
from nsactor.envs import make_env, registered_tasks
from nsactor.envs.registry import get_task_class
from nsactor.envs.seeding import episode_seeds
from nsactor.envs.sim.task import Keyframe

TASKS = registered_tasks()


@pytest.fixture(scope="module", params=TASKS)
def env(request):
    e = make_env(request.param, cameras=(), nerf_views=0)
    yield e
    e.close()


def test_nothing_and_noop_are_not_success(env):
    for s in episode_seeds(7, env.task.name, 3):
        env.reset_scene(s)
        assert not env.task.success(env.sim)
        pos, quat = env.sim.tcp_pose()
        env.executor.execute(Keyframe(pos, quat, gripper_open=1, ignore_collisions=1))
        assert not env.task.success(env.sim)


def test_success_fires_on_expert_final_state(env):
    for s in episode_seeds(8, env.task.name, 3):
        env.reset_scene(s)
        for kf in list(env.expert_plan):
            env.executor.execute(kf)
        assert env.task.success(env.sim)


def test_every_variation_reachable_and_instructions_match_templates(env):
    task = env.task
    rng = np.random.default_rng(0)
    seen = {task.sample_variation(rng) for _ in range(50 * task.num_variations)}
    assert seen == set(range(task.num_variations))
    for v in range(task.num_variations):
        strings = task.instructions(v)
        assert len(strings) == len(task.templates)
        name = task.variation_names[v] if task.variation_names else None
        for t, s in zip(task.templates, strings, strict=True):
            assert s == (t % name if "%s" in t else t)
    with pytest.raises(ValueError, match="out of range"):
        task.instructions(task.num_variations)


def test_expert_is_deterministic_given_the_seed(env):
    seed = episode_seeds(9, env.task.name, 1)[0]
    plans = []
    for _ in range(2):
        env.reset_scene(seed)
        plans.append([np.concatenate([k.position, k.quaternion, [k.gripper_open, k.ignore_collisions]])
                      for k in env.expert_plan])
    np.testing.assert_array_equal(np.array(plans[0]), np.array(plans[1]))


def test_rlbench_variation_counts():
    expected = {"slide_block_to_color_target": 4, "phone_on_base": 1, "turn_tap": 2, "reach_and_drag": 20,
                "open_fridge": 1, "put_item_in_drawer": 3, "sweep_to_dustpan_of_size": 2, "meat_off_grill": 2,
                "place_wine_at_rack_location": 3, "put_money_in_safe": 3}
    for name in TASKS:
        if name in expected:
            assert get_task_class(name).num_variations == expected[name]
