"""Every failure is reported as a flag (never raised inside step) and the env stays usable."""

import numpy as np
import pytest
import torch
from nsactor.envs import keys as K
from nsactor.envs import make_env
from nsactor.envs.sim.execution import ExecutionConfig
from tensordict import TensorDict


def _action(pos, quat=(0.0, 1.0, 0.0, 0.0), open_=1, ignore=1):
    return TensorDict(
        {K.ACTION: {
            K.POSITION: torch.tensor(pos, dtype=torch.float32),
            K.QUATERNION: torch.tensor(quat, dtype=torch.float32),
            K.GRIPPER_OPEN: torch.tensor([open_]),
            K.IGNORE_COLLISIONS: torch.tensor([ignore]),
        }},
        batch_size=[],
    )


@pytest.fixture(scope="module")
def env():
    e = make_env("phone_on_base", cameras=("front",), nerf_views=0, image_size=32, seed=0)
    yield e
    e.close()


def _flags(td):
    return {f for f in K.FAILURE_FLAGS if bool(td["next", f])}


def _still_usable(env, allowed=frozenset()):
    td = env.reset()
    td[K.ACTION] = td[K.EXPERT].select(*K.ACTION_FIELDS)
    out = env.step(td)
    assert _flags(out) <= allowed, _flags(out)
    assert float(out["next", K.GOAL_POS_ERROR]) < 0.005
    assert np.all(np.isfinite(env.sim.data.qpos))


def test_out_of_workspace(env):
    env.reset()
    q0 = env.sim.arm_qpos()
    out = env.step(_action([2.0, 0.0, 1.0]))
    assert _flags(out) == {K.OUT_OF_WORKSPACE}
    np.testing.assert_allclose(env.sim.arm_qpos(), q0)
    assert not bool(out["next", K.DONE])
    _still_usable(env)


def test_ik_failed_unreachable_goal(env):
    env.reset()
    q0 = env.sim.arm_qpos()
    # inside the scene bounds but behind and below the robot base, tool pointing up: no IK solution
    out = env.step(_action([-0.29, 0.0, 0.62], quat=(1.0, 0.0, 0.0, 0.0)))
    assert _flags(out) == {K.IK_FAILED}
    np.testing.assert_allclose(env.sim.arm_qpos(), q0)  # nothing moved
    assert float(out["next", K.GOAL_POS_ERROR]) > 0.1
    _still_usable(env)


def test_unstable_physics_is_caught_and_restored(env):
    env.reset()
    q0 = env.sim.data.qpos.copy()

    def blow_up(frame_index):
        env.sim.data.qvel[0] = np.nan

    env.executor.on_record = blow_up
    try:
        out = env.step(_action([0.3, 0.1, 1.1]))
    finally:
        env.executor.on_record = None
    assert K.UNSTABLE in _flags(out)
    np.testing.assert_allclose(env.sim.data.qpos, q0)  # restored to the pre-keyframe state
    assert np.all(np.isfinite(env.sim.data.qvel))
    _still_usable(env)


def test_exec_timeout():
    env = make_env("phone_on_base", cameras=(), nerf_views=0, seed=0,
                   execution=ExecutionConfig(settle_velocity=0.0, max_settle_time=0.02))
    env.reset()
    out = env.step(_action([0.3, 0.1, 1.1]))
    assert _flags(out) == {K.EXEC_TIMEOUT}
    _still_usable(env, allowed={K.EXEC_TIMEOUT})
    env.close()


def test_truncated_after_budget():
    env = make_env("phone_on_base", cameras=(), nerf_views=0, seed=0, max_keyframes=2)
    td = env.reset()
    pos, quat = env.sim.tcp_pose()
    for _ in range(2):
        out = env.step(_action(pos.tolist(), quat.tolist()))
        td = out["next"]
    assert bool(td[K.TRUNCATED]) and bool(td[K.DONE]) and not bool(td[K.TERMINATED])
    env.close()
