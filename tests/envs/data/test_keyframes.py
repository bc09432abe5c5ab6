import numpy as np
import pytest
from nsactor.envs import make_env, registered_tasks
from nsactor.envs.data.keyframes import discover_keyframes, matches_commanded
from nsactor.envs.seeding import episode_seeds


def test_heuristic_on_synthetic_trajectory():
    # moving, stop at 5, moving, gripper closes at 11, moving, last frame
    vel = np.ones((16, 7))
    vel[5] = 0.0
    vel[10] = 0.0
    grip = np.array([1] * 11 + [0] * 5)
    assert discover_keyframes(vel, grip) == [5, 11, 15]


def test_refractory_buffer_suppresses_repeated_stops():
    vel = np.ones((12, 7))
    vel[3:7] = 0.0  # a 4-frame stop yields one keyframe
    assert discover_keyframes(vel, np.ones(12, dtype=int)) == [3, 11]


@pytest.mark.parametrize("task", registered_tasks())
def test_recovers_commanded_keyframes_on_expert_demos(task):
    env = make_env(task, cameras=(), nerf_views=0)
    matched = 0
    seeds = episode_seeds(123, task, 10)
    for s in seeds:
        env.reset_scene(s)
        for kf in list(env.expert_plan):
            env.executor.execute(kf)
        tr = env.trajectory
        commanded = np.flatnonzero(tr["keyframe_end"]).tolist()
        assert len(commanded) == len(env.expert_plan)
        matched += matches_commanded(discover_keyframes(tr["joint_velocities"], tr["gripper_open"]), commanded, 0)
    assert matched / len(seeds) >= 0.95
    env.close()
