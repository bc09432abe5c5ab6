"""The slide expert that plans from the current state (``Task.replan``, the DAgger relabeller of off-plan states)."""

import numpy as np
import pytest
from nsactor.envs import make_env
from nsactor.envs.geometry import euler_xyz_deg_to_quat, quat_multiply

TASK = "slide_block_to_color_target"


@pytest.fixture(scope="module")
def env():
    e = make_env(TASK, cameras=(), nerf_views=0)
    yield e
    e.close()


def _replan_until_done(e, limit=12) -> bool:
    for _ in range(limit):
        plan = e.task.replan(e.sim)
        if not plan:
            break
        e.executor.execute(plan[0])
    return e.task.success(e.sim)


def test_from_the_initial_scene_the_replanned_pushes_are_the_fixed_paths(env):
    for seed in range(4):
        env.reset_scene(seed)
        plan, again = env.expert_plan, env.task.replan(env.sim)
        assert len(again) == len(plan)
        # the same push ends (the detour around the block may take another route than RLBench's retreat)
        assert np.linalg.norm(again[-1].position - plan[-1].position) < 0.01
        assert [k.ignore_collisions for k in again] == [k.ignore_collisions for k in plan]


def test_a_displaced_block_is_still_pushed_onto_its_target(env):
    rng = np.random.default_rng(0)
    for seed in range(4):
        env.reset_scene(seed)
        pos, quat = env.sim.body_pose("block/")
        offset = np.r_[rng.uniform(-0.06, 0.06, 2), 0.0]
        env.sim.set_free_pose("block/", pos + offset, quat)
        env.sim.forward()
        assert _replan_until_done(env), (seed, offset)


def test_nothing_left_on_success_and_no_move_for_a_tipped_block(env):
    env.reset_scene(0)
    for kf in env.expert_plan:
        env.executor.execute(kf)
    assert env.task.success(env.sim) and env.task.replan(env.sim) == []
    env.reset_scene(0)
    pos, _ = env.sim.body_pose("block/")
    env.sim.set_free_pose("block/", pos + np.array([0, 0, 0.02]), euler_xyz_deg_to_quat([45.0, 0.0, 0.0]))
    env.sim.forward()
    assert env.task.replan(env.sim) is None
    # a cube resting on a side face, turned about the vertical, is not tipped: it still gets pushes
    env.reset_scene(0)
    quat = quat_multiply(euler_xyz_deg_to_quat([0.0, 0.0, 45.0]), euler_xyz_deg_to_quat([90.0, 0.0, 0.0]))
    env.sim.set_free_pose("block/", pos, quat)
    env.sim.forward()
    assert env.task.replan(env.sim)


def test_experts_that_plan_from_the_initial_scene_only_do_not_replan():
    e = make_env("phone_on_base", cameras=(), nerf_views=0)
    e.reset_scene(0)
    assert e.task.replan(e.sim) is None
    e.close()
