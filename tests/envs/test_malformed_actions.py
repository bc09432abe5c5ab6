import pytest
import torch
from nsactor.envs import keys as K
from nsactor.envs import make_env
from tensordict import TensorDict


def _good():
    return {
        K.POSITION: torch.tensor([0.3, 0.0, 1.1]),
        K.QUATERNION: torch.tensor([0.0, 1.0, 0.0, 0.0]),
        K.GRIPPER_OPEN: torch.tensor([1]),
        K.IGNORE_COLLISIONS: torch.tensor([1]),
    }


@pytest.fixture(scope="module")
def env():
    e = make_env("slide_block_to_color_target", cameras=(), nerf_views=0, seed=0)
    e.reset()
    yield e
    e.close()


@pytest.mark.parametrize(
    "field, value, match",
    [
        (K.POSITION, torch.tensor([0.3, 0.0]), r"'position' has shape \(2,\), expected \(3,\)"),
        (K.POSITION, torch.tensor([0, 0, 1]), r"'position' has dtype torch.int64, expected a floating"),
        (K.POSITION, torch.tensor([0.3, float("nan"), 1.0]), r"'position' contains NaN"),
        (K.QUATERNION, torch.tensor([0.0, 2.0, 0.0, 0.0]), r"'quaternion' must be a unit quaternion .* norm 2.0"),
        (K.QUATERNION, torch.tensor([1.0, 0.0, 0.0]), r"'quaternion' has shape \(3,\), expected \(4,\)"),
        (K.GRIPPER_OPEN, torch.tensor([0.5]), r"'gripper_open' has dtype torch.float32, expected an integer"),
        (K.GRIPPER_OPEN, torch.tensor([2]), r"'gripper_open' must be 0 or 1, got 2"),
        (K.IGNORE_COLLISIONS, torch.tensor([[1]]), r"'ignore_collisions' has shape \(1, 1\), expected \(1,\)"),
        (K.IGNORE_COLLISIONS, torch.tensor([-1]), r"'ignore_collisions' must be 0 or 1, got -1"),
    ],
)
def test_malformed_action_raises_value_error(env, field, value, match):
    action = _good()
    action[field] = value
    with pytest.raises(ValueError, match=match):
        env.step(TensorDict({K.ACTION: action}, batch_size=[]))


def test_missing_field(env):
    action = _good()
    del action[K.QUATERNION]
    with pytest.raises(ValueError, match="'quaternion' is missing"):
        env.step(TensorDict({K.ACTION: action}, batch_size=[]))
