"""open_fridge specifics: the top door's 70 deg condition, door friction, the fitted placement, arc helpers."""

import numpy as np
import pytest
from nsactor.envs import make_env
from nsactor.envs.geometry import SCENE_BOUNDS
from nsactor.envs.sim.articulated import JointDynamics, arc_points
from nsactor.envs.sim.tasks.open_fridge import BODY_XY, OpenFridge, _overlaps_home_arm


@pytest.fixture(scope="module")
def env():
    e = make_env("open_fridge", cameras=(), nerf_views=0)
    yield e
    e.close()


def test_only_the_top_door_past_70_deg_counts(env):
    env.reset_scene(0)
    sim, task = env.sim, env.task
    for angle, expected in ((75.0, True), (65.0, False)):
        sim.set_joint_qpos(task.TOP_JOINT, np.deg2rad(angle))
        assert task.success(sim) is expected
    sim.set_joint_qpos(task.TOP_JOINT, 0.0)
    sim.set_joint_qpos(task.BOTTOM_JOINT, np.deg2rad(85.0))
    assert not task.success(sim)


def test_door_stays_where_it_is_left(env):
    door = set(env.sim.body_geoms("fridge_top_door/"))
    for seed in range(20):  # a scene where the opened door touches nothing (it can reach the arm's home pose)
        env.reset_scene(seed)
        env.sim.set_joint_qpos(env.task.TOP_JOINT, np.deg2rad(40.0))
        env.sim.forward()
        contacts = [env.sim.data.contact[i] for i in range(env.sim.data.ncon)]
        if not any(c.geom1 in door or c.geom2 in door for c in contacts):
            break
    env.executor._step(500)  # 1 s
    assert abs(np.rad2deg(env.sim.joint_qpos(env.task.TOP_JOINT)) - 40.0) < 0.5


def test_placement_fits_the_bounds_and_clears_the_home_arm():
    task, rng = OpenFridge(), np.random.default_rng(0)
    (x0, x1), (y0, y1) = BODY_XY
    corners = np.array([[x, y] for x in (x0, x1) for y in (y0, y1)])
    yaws = []
    for _ in range(200):
        pos, yaw = task.sample_base_pose(rng)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s], [s, c]])
        body = corners @ rot.T + pos[:2]
        assert np.all(body >= np.array(SCENE_BOUNDS[:2])) and np.all(body <= np.array(SCENE_BOUNDS[3:5]))
        assert not _overlaps_home_arm(pos[:2], rot)
        yaws.append(yaw)
    assert min(yaws) < -0.6 and max(yaws) > 0.6  # the yaw still covers RLBench's +-45 deg range


def test_arc_points_turn_about_the_hinge():
    pts = arc_points((1.0, 2.0), (1.0, 3.0), [0.0, np.pi / 2])
    np.testing.assert_allclose(pts, [[1.0, 3.0], [0.0, 2.0]], atol=1e-12)


def test_joint_dynamics_are_validated():
    with pytest.raises(ValueError, match="range"):
        JointDynamics(frictionloss=0.1, damping=0.1, armature=0.01, range=(1.0, 0.0))
    with pytest.raises(ValueError, match=">= 0"):
        JointDynamics(frictionloss=-0.1, damping=0.1, armature=0.01, range=(0.0, 1.0))
