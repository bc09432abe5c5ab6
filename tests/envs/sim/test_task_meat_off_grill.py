"""meat_off_grill specifics: only the named meat counts, it must be released, the meat rests on the grate; the
scene-centred base placement (shared with the other pick-and-place tasks) keeps the yaw uniform."""

import numpy as np
import pytest
from nsactor.envs import make_env
from nsactor.envs.sim.placement import centered_base_pose, world_xy
from nsactor.envs.sim.tasks.meat_off_grill import CHICKEN_R, GRATE_Z, SIDE_REL, STEAK_HALF


@pytest.fixture(scope="module")
def env():
    e = make_env("meat_off_grill", cameras=(), nerf_views=0)
    yield e
    e.close()


def _put_beside_grill(env, meat, rest_z):
    pos, quat = env.task.to_world(env.sim, (*SIDE_REL, rest_z + 0.001))
    env.sim.set_free_pose(f"{meat}/", pos, quat)
    env.sim.forward()


@pytest.mark.parametrize("variation", [0, 1])
def test_only_the_named_meat_beside_the_grill_counts(env, variation):
    env.reset_scene(3, variation=variation)
    named, other = ("chicken", "steak") if variation == 0 else ("steak", "chicken")
    rest = {"chicken": CHICKEN_R, "steak": STEAK_HALF[2]}
    _put_beside_grill(env, other, rest[other])
    assert not env.task.success(env.sim)
    _put_beside_grill(env, named, rest[named])
    assert env.task.success(env.sim)
    env.sim.gripper_open_cmd = 0  # commanded closed: RLBench's NothingGrasped fails
    assert not env.task.success(env.sim)


def test_meat_rests_on_the_grate(env):
    env.reset_scene(11)
    start = {m: env.sim.body_pose(f"{m}/")[0] for m in ("chicken", "steak")}
    env.executor._step(500)  # 1 s more
    base_z = env.sim.body_pose(env.task.BASE)[0][2]
    for meat, rest in (("chicken", CHICKEN_R), ("steak", STEAK_HALF[2])):
        pos = env.sim.body_pose(f"{meat}/")[0]
        assert pos[2] - base_z == pytest.approx(GRATE_Z + rest, abs=2e-3)
        assert np.linalg.norm(pos - start[meat]) < 2e-3  # neither rolls nor slides


def test_placements_keep_the_scene_in_bounds_and_reach(env):
    rng = np.random.default_rng(0)
    for _ in range(50):
        pos, yaw = env.task.sample_base_pose(rng)
        assert env.task._placeable(pos, yaw)


def test_centered_base_pose_keeps_the_yaw_uniform_and_honours_accept():
    rng = np.random.default_rng(0)
    center_rel = (0.1, -0.2)
    accept = lambda pos, yaw: world_xy(pos, yaw, [center_rel])[0, 1] > 0.0  # noqa: E731
    yaws = []
    for _ in range(200):
        pos, yaw = centered_base_pose(rng, center_rel, ((0.1, 0.3), (-0.2, 0.2)), (-1.0, 1.0), accept)
        c = world_xy(pos, yaw, [center_rel])[0]
        assert 0.1 <= c[0] <= 0.3 and 0.0 < c[1] <= 0.2
        yaws.append(yaw)
    assert min(yaws) < -0.8 and max(yaws) > 0.8
    a = centered_base_pose(np.random.default_rng(3), center_rel, ((0.1, 0.3), (-0.2, 0.2)), (-1.0, 1.0), accept)
    b = centered_base_pose(np.random.default_rng(3), center_rel, ((0.1, 0.3), (-0.2, 0.2)), (-1.0, 1.0), accept)
    np.testing.assert_array_equal(a[0], b[0])
