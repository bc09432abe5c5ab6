"""place_wine_at_rack_location specifics: the cylinder sensors (exact box-cylinder overlap) tell the slots apart,
the cradles hold the bottle, the side-grasp orientation helper."""

import numpy as np
import pytest
from nsactor.envs import make_env
from nsactor.envs.geometry import quat_to_matrix
from nsactor.envs.sim.placement import box_cylinder_distance, tool_quat
from nsactor.envs.sim.tasks.place_wine_at_rack_location import GRASP_Y, GRASP_Z, SLOT_X, SLOT_Z, PlaceWineAtRackLocation

_AXIS = np.array([0.0, 1.0, 0.0])  # cylinder radius 0.02, half length 0.1 at the origin, axis along y


def _box(center, half=(0.01, 0.01, 0.01), yaw=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.asarray(center, float), np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.asarray(half, float)


@pytest.mark.parametrize(
    "center, expected",
    [
        ((0.05, 0.0, 0.0), 0.05 - 0.01 - 0.02),  # beside the mantle
        ((0.0, 0.13, 0.0), 0.13 - 0.01 - 0.1),  # beyond an end cap
        ((0.04, 0.12, 0.0), np.hypot(0.04 - 0.01 - 0.02, 0.12 - 0.01 - 0.1)),  # diagonally past the cap's rim
        ((0.0, 0.0, 0.0), 0.0),  # inside
        ((0.025, 0.05, 0.0), 0.0),  # overlapping the mantle
    ],
)
def test_box_cylinder_distance(center, expected):
    d = box_cylinder_distance(_box(center), np.zeros(3), _AXIS, 0.02, 0.1)
    assert d == pytest.approx(expected, abs=2e-4)


def test_box_cylinder_distance_is_exact_where_approximations_are_not():
    # Beyond an end cap, on the axis: inside the capsule of the same radius, 2 cm from the cylinder.
    assert box_cylinder_distance(_box((0.0, 0.125, 0.0), (0.005,) * 3), np.zeros(3), _AXIS, 0.02, 0.1) == (
        pytest.approx(0.02, abs=2e-4))
    # Diagonally off the mantle: inside the square box circumscribing the cylinder, 4 mm from the cylinder.
    d = box_cylinder_distance(_box((0.019, 0.0, 0.019), (0.002,) * 3), np.zeros(3), _AXIS, 0.02, 0.1)
    assert d == pytest.approx(np.hypot(0.017, 0.017) - 0.02, abs=2e-4)


def test_tool_quat_axes():
    z, y = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0), np.array([0.0, 1.0, 0.3])
    rot = quat_to_matrix(tool_quat(z, y))
    np.testing.assert_allclose(rot[:, 2], z, atol=1e-12)
    assert rot[:, 1] @ np.array([0.0, 1.0, 0.0]) > 0.95 and abs(rot[:, 1] @ z) < 1e-12
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="parallel"):
        tool_quat(z, 2 * z)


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
