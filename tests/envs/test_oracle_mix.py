"""OracleMixPolicy: the evaluation diagnostic that swaps chosen action fields for the expert's."""

import pytest
import torch
from nsactor.envs import keys as K
from nsactor.envs import make_env
from nsactor.envs.experts import OracleMixPolicy
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase


class _Fixed(TensorDictModuleBase):
    """Always the same reachable keyframe, gripper open: never solves a task."""

    in_keys = [K.PROPRIO]
    out_keys = [(K.ACTION, f) for f in K.ACTION_FIELDS]

    def forward(self, td):
        td.set((K.ACTION, K.POSITION), torch.tensor([0.3, 0.0, 1.2]))
        td.set((K.ACTION, K.QUATERNION), torch.tensor([0.0, 1.0, 0.0, 0.0]))
        td.set((K.ACTION, K.GRIPPER_OPEN), torch.ones(1, dtype=torch.int64))
        td.set((K.ACTION, K.IGNORE_COLLISIONS), torch.zeros(1, dtype=torch.int64))
        return td


def _success(policy, seed=3):
    env = make_env("phone_on_base", cameras=(), nerf_views=0)
    td = env.reset(TensorDict({K.EPISODE_SEED: torch.tensor([seed])}, []))
    out = env.rollout(8, policy, tensordict=td, auto_reset=False, break_when_any_done=True)
    env.close()
    return bool(out["next", "success"].any())


def test_all_fields_from_the_expert_solve_the_task_and_none_do_not():
    assert _success(OracleMixPolicy(_Fixed(), K.ACTION_FIELDS))
    assert not _success(OracleMixPolicy(_Fixed(), ()))
    # the rotation and gripper alone are not enough: the fixed position is wrong
    assert not _success(OracleMixPolicy(_Fixed(), (K.QUATERNION, K.GRIPPER_OPEN, K.IGNORE_COLLISIONS)))


def test_unknown_field_is_named():
    with pytest.raises(ValueError, match="rotation"):
        OracleMixPolicy(_Fixed(), ("rotation",))
