"""OracleMixPolicy: the evaluation diagnostic that swaps chosen action fields for the expert's."""

import pytest
import torch
from fixed_policy import FixedPose
from nsactor.envs import keys as K
from nsactor.envs import make_env
from nsactor.envs.experts import OracleMixPolicy
from tensordict import TensorDict


def _success(policy, seed=3):
    env = make_env("phone_on_base", cameras=(), nerf_views=0)
    td = env.reset(TensorDict({K.EPISODE_SEED: torch.tensor([seed])}, []))
    out = env.rollout(8, policy, tensordict=td, auto_reset=False, break_when_any_done=True)
    env.close()
    return bool(out["next", "success"].any())


def test_all_fields_from_the_expert_solve_the_task_and_none_do_not():
    assert _success(OracleMixPolicy(FixedPose(), K.ACTION_FIELDS))
    assert not _success(OracleMixPolicy(FixedPose(), ()))
    # the rotation and gripper alone are not enough: the fixed position is wrong
    assert not _success(OracleMixPolicy(FixedPose(), (K.QUATERNION, K.GRIPPER_OPEN, K.IGNORE_COLLISIONS)))


def test_unknown_field_is_named():
    with pytest.raises(ValueError, match="rotation"):
        OracleMixPolicy(FixedPose(), ("rotation",))
