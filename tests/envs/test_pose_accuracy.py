from nsactor.envs import make_env
from nsactor.envs.benchmarks import pose_accuracy


def test_reached_pose_within_5mm_and_3deg_over_200_goals():
    env = make_env("slide_block_to_color_target", cameras=(), nerf_views=0)
    acc = pose_accuracy(env, n=200, seed=0)
    env.close()
    assert acc["goals_with_flags"] == 0
    assert acc["ee_pos_err_mm_max"] <= 5.0, acc
    assert acc["ee_rot_err_deg_max"] <= 3.0, acc
