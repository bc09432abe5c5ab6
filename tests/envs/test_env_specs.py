"""Spec and rollout checks over every registered task (dm_control's manipulation_test pattern)."""

import functools

import pytest
import torch
from nsactor.envs import keys as K
from nsactor.envs import make_env, registered_tasks
from nsactor.envs.experts import ExpertPolicy
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

TASKS = registered_tasks()


@pytest.mark.parametrize("task", TASKS)
def test_check_env_specs_and_random_rollout(task):
    env = make_env(task, nerf_views=2, nerf_image_size=32, image_size=64, seed=0)
    check_env_specs(env, seed=0)
    rollout = env.rollout(3, break_when_any_done=False)
    assert rollout.batch_size == torch.Size([3])
    assert rollout["next", K.REWARD].shape == (3, 1)
    assert rollout[K.CAMERAS, "front", K.RGB].dtype == torch.uint8
    assert rollout[K.NERF, K.SEMANTIC].max() < len(env.semantic_labels)
    assert isinstance(rollout[0][K.INSTRUCTION], str) and rollout[0][K.INSTRUCTION]
    env.close()


# Worker processes for three kinds of task (a free block, an articulated door, the longest plan): each ParallelEnv
# costs a process start-up, and every task's env is already built and rolled out in-process above.
@pytest.mark.parametrize("task", ["slide_block_to_color_target", "open_fridge", "put_item_in_drawer"])
def test_parallel_env_expert_rollout(task):
    env = ParallelEnv(2, functools.partial(make_env, task, nerf_views=0, image_size=64, cameras=("front",)))
    try:
        env.set_seed(0)
        rollout = env.rollout(3, ExpertPolicy(), break_when_any_done=False)
        assert rollout.batch_size == torch.Size([2, 3])
        assert rollout[K.CAMERAS, "front", K.POINTS].shape == (2, 3, 64, 64, 3)
        instructions = rollout[K.INSTRUCTION]
        assert len(instructions) == 2
        # the two workers got different scenes
        assert not torch.equal(rollout[0, 0][K.EPISODE_SEED], rollout[1, 0][K.EPISODE_SEED])
    finally:
        env.close()


def test_parallel_env_specs_and_random_rollout():
    env = ParallelEnv(2, functools.partial(make_env, "phone_on_base", nerf_views=0, image_size=64, cameras=("front",)))
    try:
        check_env_specs(env, seed=0)
        rollout = env.rollout(3, break_when_any_done=False)  # random keyframe actions from the action spec
        assert rollout.batch_size == torch.Size([2, 3])
        assert rollout["next", K.REWARD].shape == (2, 3, 1)
    finally:
        env.close()
