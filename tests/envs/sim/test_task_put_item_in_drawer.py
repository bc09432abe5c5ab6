"""put_item_in_drawer specifics: success volumes move with their drawer, only the named drawer counts."""

import numpy as np
import pytest
from nsactor.envs import make_env
from nsactor.envs.sim.articulated import joint_name
from nsactor.envs.sim.tasks.put_item_in_drawer import LEVELS, PutItemInDrawer


@pytest.fixture(scope="module")
def env():
    e = make_env("put_item_in_drawer", cameras=(), nerf_views=0)
    yield e
    e.close()


def test_sensor_moves_with_its_drawer(env):
    env.reset_scene(0)
    sim = env.sim
    before = sim.site_pose(PutItemInDrawer.sensor(1))[0]
    sim.set_joint_qpos(joint_name("drawer_middle", "joint"), 0.2)
    sim.forward()
    after = sim.site_pose(PutItemInDrawer.sensor(1))[0]
    pull = env.task.to_world(sim, (0.0, 0.2, 0.0))[0] - env.task.to_world(sim, (0.0, 0.0, 0.0))[0]
    np.testing.assert_allclose(after - before, pull, atol=1e-9)


@pytest.mark.parametrize("level", [0, 2])
def test_item_in_an_open_drawer_counts_for_that_drawer_only(env, level):
    for variation in range(len(LEVELS)):
        env.reset_scene(5, variation=variation)
        sim, task = env.sim, env.task
        sim.set_joint_qpos(joint_name(f"drawer_{LEVELS[level]}", "joint"), 0.2)
        sim.forward()
        centre, quat = sim.site_pose(PutItemInDrawer.sensor(level))
        sim.set_free_pose("item/", centre, quat)
        sim.forward()
        assert task.success(sim) is (variation == level)


def test_drawer_stays_where_it_is_left(env):
    env.reset_scene(2)
    joint = joint_name("drawer_top", "joint")
    env.sim.set_joint_qpos(joint, 0.15)
    env.sim.forward()
    env.executor._step(500)  # 1 s
    assert abs(env.sim.joint_qpos(joint) - 0.15) < 0.002
