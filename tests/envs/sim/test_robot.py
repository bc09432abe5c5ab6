import mujoco
import numpy as np
from dm_control import mjcf
from nsactor.envs.geometry import quat_to_matrix
from nsactor.envs.sim.arena import ROBOT_BASE_POS, build_arena
from nsactor.envs.sim.robot import HOME_QPOS, JOINT_LOWER, JOINT_UPPER, build_panda
from nsactor.envs.sim.scene import Sim


def _sim():
    arena = build_arena()
    frame = arena.worldbody.attach(build_panda())
    frame.pos = ROBOT_BASE_POS
    return Sim(mjcf.Physics.from_mjcf_model(arena))


def test_home_pose_matches_rlbench():
    sim = _sim()
    sim.data.qpos[sim.arm_qpos_adr] = HOME_QPOS
    sim.forward()
    pos, quat = sim.tcp_pose()
    # RLBench: TCP near (0.28, 0, 1.45), pointing down with 10 deg of pitch
    np.testing.assert_allclose(pos, [0.28, 0.0, 1.45], atol=0.01)
    tool_z = quat_to_matrix(quat)[:, 2]
    assert np.isclose(np.degrees(np.arccos(-tool_z[2])), 10.0, atol=0.5)


def test_joint_limits_are_frankas():
    sim = _sim()
    rng = sim.model.jnt_range[[sim.model.joint(f"panda/joint{i}").id for i in range(1, 8)]]
    np.testing.assert_allclose(rng[:, 0], JOINT_LOWER)
    np.testing.assert_allclose(rng[:, 1], JOINT_UPPER)


def test_servos_hold_home_with_gravity_compensation():
    sim = _sim()
    sim.data.qpos[sim.arm_qpos_adr] = HOME_QPOS
    sim.data.ctrl[sim.arm_actuators] = HOME_QPOS
    sim.data.ctrl[sim.gripper_actuator] = 0.04
    mujoco.mj_step(sim.model, sim.data, nstep=1000)  # 2 s
    assert np.abs(sim.arm_qpos() - HOME_QPOS).max() < 1e-3
    assert np.abs(sim.arm_qvel()).max() < 1e-3
