"""sweep_to_dustpan_of_size specifics: all five dirt pieces in the named pan, a broom held by friction."""

import mujoco
import numpy as np
import pytest
from nsactor.envs import make_env
from nsactor.envs.sim.tasks.sweep_to_dustpan_of_size import DIRT_HALF, DIRT_REL, HEAD_HALF
from nsactor.envs.sim.tools import relative_pose

TALL_BOX, SHORT_BOX = (0.0, -0.275), (0.041, 0.187)  # RLBench success volume centres (rel)


@pytest.fixture(scope="module")
def env():
    e = make_env("sweep_to_dustpan_of_size", cameras=(), nerf_views=0)
    yield e
    e.close()


def _put_dirt(env, center, n_inside):
    sim, task = env.sim, env.task
    for i in range(5):
        x, y = (center[0] - 0.04 + 0.02 * i, center[1]) if i < n_inside else (0.3, 0.0)
        sim.set_free_pose(f"dirt{i}/", *task.to_world(sim, (x, y, DIRT_HALF + 0.02)))
    sim.forward()


def test_success_needs_all_five_pieces_in_the_named_dustpan(env):
    env.reset_scene(3, variation=0)
    task = env.task
    _put_dirt(env, TALL_BOX, 5)
    assert task.success(env.sim)
    task.variation = 1  # the short dustpan is named: dirt in the tall one does not count
    assert not task.success(env.sim)
    _put_dirt(env, SHORT_BOX, 5)
    assert task.success(env.sim)
    _put_dirt(env, SHORT_BOX, 4)
    assert not task.success(env.sim)


def test_scene_starts_at_rest(env):
    env.reset_scene(4)
    sim = env.sim
    base = sim.body_pose(env.task.BASE)
    broom0 = relative_pose(base, sim.body_pose("broom/"))[0]
    assert abs(broom0[2] - HEAD_HALF[2]) < 0.002  # head flat on the table, handle leaning on the holder
    for i, (x, y) in enumerate(DIRT_REL):
        np.testing.assert_allclose(relative_pose(base, sim.body_pose(f"dirt{i}/"))[0], (x, y, DIRT_HALF), atol=2e-3)
    mujoco.mj_step(sim.model, sim.data, nstep=250)  # 0.5 s
    assert np.linalg.norm(relative_pose(base, sim.body_pose("broom/"))[0] - broom0) < 0.002


def test_broom_is_lifted_by_a_friction_grasp_and_kept_level(env):
    assert not env.executor.config.magic_grasp
    env.reset_scene(5)
    base = env.sim.body_pose(env.task.BASE)
    for kf in env.expert_plan[:4]:  # approach, grasp, lift, over the sweep start
        env.executor.execute(kf)
    weld = mujoco.mj_name2id(env.sim.model, mujoco.mjtObj.mjOBJ_EQUALITY, "magic_broom")
    assert weld >= 0 and not env.sim.data.eq_active[weld]  # no magic attach
    assert env.sim.grasping("broom/")
    pos, quat = relative_pose(base, env.sim.body_pose("broom/"))
    assert pos[2] > HEAD_HALF[2] + 0.04
    assert abs(quat[0]) > np.cos(np.radians(3.0) / 2)  # head within 3 deg of its holder orientation
