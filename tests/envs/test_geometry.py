import numpy as np
import pytest
from nsactor.envs import geometry as G


def test_rotation_bins_round_trip_exact():
    rng = np.random.default_rng(0)
    bins = rng.integers(0, 72, size=(500, 3))
    bins[:, 1] = rng.integers(19, 54, size=500)  # keep pitch away from the +-90 deg gimbal lock
    back = G.quat_to_discrete_euler(G.discrete_euler_to_quat(bins))
    np.testing.assert_array_equal(back, bins)


def test_quat_to_bins_to_quat_within_half_bin():
    rng = np.random.default_rng(1)
    q = G.normalize_quaternion(rng.normal(size=(500, 4)))
    q2 = G.discrete_euler_to_quat(G.quat_to_discrete_euler(q))
    # each Euler angle is off by at most half a bin (2.5 deg); the geodesic error is bounded by their sum
    assert np.all(G.quat_angle_deg(q, q2) <= 3 * 2.5 + 1e-6)


def test_peract_bin_convention_and_wrap():
    # identity -> euler (0,0,0) + 180 = 180 deg -> bin 36 on each axis
    np.testing.assert_array_equal(G.quat_to_discrete_euler(np.array([1.0, 0, 0, 0])), [36, 36, 36])
    # roll of +180 deg -> 360 deg -> bin 72 wraps to 0
    assert G.quat_to_discrete_euler(G.euler_xyz_deg_to_quat([179.9, 0, 0]))[0] == 0
    # q and -q are the same rotation and the same label
    q = G.euler_xyz_deg_to_quat([10, 20, 30])
    np.testing.assert_array_equal(G.quat_to_discrete_euler(q), G.quat_to_discrete_euler(-q))


def test_voxel_index_round_trip_and_clipping():
    idx = np.array([[0, 0, 0], [99, 99, 99], [12, 50, 73]])
    pts = G.voxel_index_to_point(idx)
    np.testing.assert_array_equal(G.point_to_voxel_index(pts), idx)
    np.testing.assert_allclose(pts[0], np.array(G.SCENE_BOUNDS[:3]) + 0.005)
    far = np.array([[10.0, -10.0, 0.0]])
    np.testing.assert_array_equal(G.point_to_voxel_index(far), [[99, 0, 0]])
    assert G.point_to_voxel_index(pts, grid_size=48).max() <= 47


def test_look_at_axes():
    m = G.look_at([1.0, 0.0, 1.0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(m[:3, 2], [-1, 0, 0], atol=1e-12)  # z forward toward the target
    np.testing.assert_allclose(m[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    assert np.isclose(np.linalg.det(m[:3, :3]), 1.0)


@pytest.mark.parametrize("fn", [G.quat_to_matrix, G.quat_to_euler_xyz_deg])
def test_batched_shapes(fn):
    q = G.normalize_quaternion(np.random.default_rng(2).normal(size=(2, 3, 4)))
    assert fn(q).shape[:2] == (2, 3)
