"""place_wine_at_rack_location specifics: the cylinder sensors tell the slots apart, the cradles hold the bottle."""

import numpy as np
import pytest
from nsactor.envs import make_env
from nsactor.envs.geometry import quat_to_matrix
from nsactor.envs.tasks.place_wine_at_rack_location import GRASP_Y, GRASP_Z, SLOT_X, SLOT_Z, PlaceWineAtRackLocation

_LYING = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])  # bottle axis (its z) along base -y: neck to the front


@pytest.fixture(scope="module")
def env():
    e = make_env("place_wine_at_rack_location", cameras=(), nerf_views=0)
    yield e
    e.close()


def _lay_in_slot(env, x, dz=0.0005):
    # body origin at the bottle's bottom; its centre of mass GRASP_Z along the axis, at GRASP_Y
    pos, quat = env.task.to_world(env.sim, (x, GRASP_Y + GRASP_Z, SLOT_Z + dz), quat_rel=_LYING)
    env.sim.set_free_pose("wine_bottle/", pos, quat)
    env.sim.forward()


def test_bottle_in_a_slot_counts_for_that_slot_only(env):
    names = PlaceWineAtRackLocation.variation_names
    for variation, target in enumerate(names):
        for loc in names:
            env.reset_scene(4, variation=variation)
            _lay_in_slot(env, SLOT_X[loc])
            assert env.task.success(env.sim) is (loc == target)


def test_bottle_beside_the_slot_axis_does_not_count(env):
    env.reset_scene(4, variation=0)
    _lay_in_slot(env, SLOT_X["middle"] + 0.03 + 0.021)  # surface 1 mm beyond the 2 cm sensor radius
    assert not env.task.success(env.sim)
    _lay_in_slot(env, SLOT_X["middle"] + 0.03 + 0.019)
    assert env.task.success(env.sim)


def test_cradles_hold_the_bottle_along_the_slot(env):
    env.reset_scene(6, variation=1)
    _lay_in_slot(env, SLOT_X["left"], dz=0.01)  # dropped from 1 cm
    env.executor._step(750)  # 1.5 s
    bpos, bquat = env.sim.body_pose(env.task.BASE)
    rot = quat_to_matrix(bquat)
    pos, quat = env.sim.body_pose("wine_bottle/")
    rel = rot.T @ (pos - bpos)
    axis = rot.T @ quat_to_matrix(quat)[:, 2]
    assert abs(rel[0] - SLOT_X["left"]) < 2e-3 and abs(rel[2] - SLOT_Z) < 2e-3
    assert axis[1] < -0.999  # still lying along the slot
    assert env.task.success(env.sim)


def test_bottle_starts_upright(env):
    env.reset_scene(8)
    _, quat = env.sim.body_pose("wine_bottle/")
    assert quat_to_matrix(quat)[2, 2] > 0.9999
