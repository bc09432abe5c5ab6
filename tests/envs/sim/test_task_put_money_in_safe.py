"""put_money_in_safe specifics: only the named shelf counts, the stack is resampled on the safe's top, the scene
never starts inside the robot."""

import numpy as np
import pytest
from nsactor.envs import make_env
from nsactor.envs.geometry import quat_multiply, quat_to_matrix
from nsactor.envs.sim.props import yaw_quat
from nsactor.envs.sim.tasks.put_money_in_safe import (
    BOUNDARY_HALF,
    SAFE_HALF,
    SAFE_REL,
    SAFE_YAW,
    SHELF_TOPS,
    STACK_HALF,
    safe_to_rel,
)


@pytest.fixture(scope="module")
def env():
    e = make_env("put_money_in_safe", cameras=(), nerf_views=0)
    yield e
    e.close()


def _safe_frame(env):
    bpos, bquat = env.sim.body_pose(env.task.BASE)
    return bpos + quat_to_matrix(bquat) @ np.array([*SAFE_REL, 0.0]), quat_to_matrix(
        quat_multiply(bquat, yaw_quat(SAFE_YAW)))


def test_stack_on_a_shelf_counts_for_that_shelf_only(env):
    for variation in range(3):
        for shelf, top in enumerate(SHELF_TOPS):
            env.reset_scene(2, variation=variation)
            pos, quat = env.task.to_world(env.sim, safe_to_rel((0.0, 0.0, top + STACK_HALF[2] + 0.0005)),
                                          quat_rel=yaw_quat(SAFE_YAW))
            env.sim.set_free_pose("dollar_stack/", pos, quat)
            env.sim.forward()
            assert env.task.success(env.sim) is (shelf == variation)


def test_stack_is_resampled_on_the_safe_top_within_the_boundary(env):
    poses = []
    for seed in range(12):
        env.reset_scene(seed)
        origin, rot = _safe_frame(env)
        pos, quat = env.sim.body_pose("dollar_stack/")
        p = rot.T @ (pos - origin)
        axes = rot.T @ quat_to_matrix(quat)
        yaw = np.arctan2(axes[1, 0], axes[0, 0])
        assert p[2] == pytest.approx(2 * SAFE_HALF[2] + STACK_HALF[2], abs=2e-3)
        assert -1e-3 <= yaw <= np.pi / 2 + 1e-3
        ex = STACK_HALF[0] * abs(np.cos(yaw)) + STACK_HALF[1] * abs(np.sin(yaw))
        ey = STACK_HALF[0] * abs(np.sin(yaw)) + STACK_HALF[1] * abs(np.cos(yaw))
        assert abs(p[0]) + ex <= BOUNDARY_HALF[0] + 1e-3 and abs(p[1]) + ey <= BOUNDARY_HALF[1] + 1e-3
        poses.append((p[0], p[1], yaw))
    assert np.ptp(np.array(poses), axis=0).min() > 0.05


def test_safe_and_door_never_start_inside_the_robot(env):
    robot = set(env.sim.robot_geoms)
    scene = set(env.sim.geoms_with_prefix("safe_"))
    for seed in range(40):
        env.reset_scene(1000 + seed)
        d = env.sim.data
        hits = [(c.geom1, c.geom2) for c in (d.contact[i] for i in range(d.ncon))
                if (c.geom1 in robot and c.geom2 in scene) or (c.geom2 in robot and c.geom1 in scene)]
        assert not hits, f"seed {1000 + seed}: robot touches the safe at reset"
