"""The cameras and the table where RLBench has them (PerAct's released data, rlbench-format.md section 3.3), and every
task's props inside the front view."""

import mujoco
import numpy as np
import pytest
from nsactor.envs import make_env, registered_tasks
from nsactor.envs.seeding import episode_seeds
from nsactor.envs.sim.arena import TABLE_HEIGHT, camera_planes, outside_view
from nsactor.envs.sim.rendering import camera_extrinsics, camera_intrinsics

# RLBench's values as recorded in PerAct's data: position (m), rotation (columns: the CoppeliaSim camera's x, y, z
# in the world), field of view, near / far
RLBENCH = {
    "front": ((1.350, 0.000, 1.580), [[0, -0.4226, -0.9063], [-1, 0, 0], [0, 0.9063, -0.4226]], 40.0, (0.01, 4.5)),
    "left_shoulder": ((-0.175, 0.200, 1.980), [[0.1736, 0.8925, 0.4162], [0.9848, -0.1574, -0.0734],
                                              [0, 0.4226, -0.9063]], 40.0, (0.01, 3.2)),
    "right_shoulder": ((-0.175, -0.200, 1.980), [[-0.1736, 0.8925, 0.4162], [0.9848, 0.1574, 0.0734],
                                                [0, 0.4226, -0.9063]], 40.0, (0.01, 3.2)),
    "overhead": ((-0.175, 0.000, 2.430), [[0, 0.9063, 0.4226], [1, 0, 0], [0, 0.4226, -0.9063]], 40.0, (0.01, 3.3)),
}
FX_128 = {40.0: 175.8386, 60.0: 110.8513}  # |fx| at 128 px in PerAct's data


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


@pytest.fixture(scope="module")
def env():
    e = make_env("phone_on_base", cameras=("front", "left_shoulder", "right_shoulder", "wrist"), nerf_views=0)
    e.reset_scene(0)
    yield e
    e.close()


@pytest.mark.parametrize("name", sorted(RLBENCH))
def test_static_cameras_at_rlbench_poses(env, name):
    m, d = env.sim.model, env.sim.data
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
    E = camera_extrinsics(m, d, cam)  # camera-to-world, OpenCV axes
    pos, R, fov, planes = RLBENCH[name]
    R_cv = np.asarray(R) @ np.diag([-1.0, -1.0, 1.0])  # CoppeliaSim camera axes -> OpenCV's
    assert np.linalg.norm(E[:3, 3] - pos) < 0.01
    assert _angle_deg(E[:3, 2], R_cv[:, 2]) < 1.0  # the optical axis
    assert _angle_deg(E[:3, 0], R_cv[:, 0]) < 1.0  # the roll: image x
    fx = camera_intrinsics(float(m.cam_fovy[cam]), 128, 128)[0, 0]
    assert abs(fx - FX_128[fov]) < 1.0
    assert camera_planes(name) == pytest.approx(planes)


def test_wrist_camera_in_the_tip_frame_as_rlbench(env):
    m, d = env.sim.model, env.sim.data
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
    tcp = env.sim.tcp_site
    R_tcp, p_tcp = d.site_xmat[tcp].reshape(3, 3), d.site_xpos[tcp]
    E = camera_extrinsics(m, d, cam)
    assert np.linalg.norm(R_tcp.T @ (E[:3, 3] - p_tcp) - (-0.050, 0.002, -0.092)) < 0.01
    assert _angle_deg(R_tcp.T @ E[:3, 2], (0.087, 0.0, 0.996)) < 1.0
    assert abs(camera_intrinsics(float(m.cam_fovy[cam]), 128, 128)[0, 0] - FX_128[60.0]) < 1.0
    assert camera_planes("wrist") == pytest.approx((0.01, 3.5))


def test_table_top_at_rlbench_height(env):
    m = env.sim.model
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
    top = env.sim.data.geom_xpos[g][2] + m.geom_size[g][2]
    assert abs(top - 0.750) < 0.003 and TABLE_HEIGHT == pytest.approx(0.750)


def test_outside_view_flags_points_off_the_image(env):
    m, d = env.sim.model, env.sim.data
    pts = np.array([[0.2, 0.0, 0.8],     # the workspace's middle: in view
                    [0.7, 0.0, 0.75],    # the table under the front camera: below its image
                    [2.0, 0.0, 1.6]])    # behind it
    assert outside_view(m, d, "front", pts).tolist() == [False, True, True]


@pytest.mark.parametrize("task", registered_tasks())
def test_every_props_centre_in_the_front_view_and_the_bounds(task):
    e = make_env(task, cameras=(), nerf_views=0)
    try:
        for seed in episode_seeds(3, task, 3):
            for v in range(e.task.num_variations):
                e.reset_scene(seed, variation=v)
                assert e.out_of_view() == [], (task, seed, v)
        # a prop moved off the view is reported (the check can fail)
        g = e.sim.task_geoms[0]
        body = e.sim.model.geom_bodyid[g]
        e.sim.model.body_pos[body] += (5.0, 0.0, 0.0)
        e.sim.forward()
        assert e.out_of_view()
    finally:
        e.close()
