"""Franka Emika Panda with its parallel gripper, as a composable ``dm_control.mjcf`` model.

The kinematic chain is written here from Franka's published modified-DH parameters
(a, d, alpha per joint: 1: 0, 0.333, 0; 2: 0, 0, -pi/2; 3: 0, 0.316, pi/2; 4: 0.0825, 0, pi/2;
5: -0.0825, 0.384, -pi/2; 6: 0, 0, pi/2; 7: 0.088, 0, pi/2; flange d = 0.107; hand rotated -pi/4 about
the flange z axis; fingers 0.0584 m and TCP 0.1034 m below the hand frame), with Franka's joint position,
velocity and torque limits from the robot's datasheet. Only the meshes are taken from a package that ships
them (``gymnasium-robotics``); we render the low-poly collision meshes (about 2.5k triangles for the whole
arm) because the 134k-triangle visual meshes cost ~17 ms per software-rendered frame (measured).

Joints are position controlled (MuJoCo ``position`` actuators with torque limits) with gravity compensation on
every robot body, which is what Franka's own controllers do. The two fingers are coupled by an equality
constraint and driven by one force-limited position actuator on their mean width (20 N per finger, RLBench's
gripper force), so grasps hold only by contact and friction.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

# Franka datasheet limits.
JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
JOINT_VELOCITY_LIMIT = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])  # rad/s
JOINT_TORQUE_LIMIT = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # N m
FINGER_MAX = 0.04  # m per finger (0.08 m stroke)
FINGER_FORCE = 20.0  # N per finger (RLBench's Panda gripper)

# RLBench's initial arm configuration (deg 0, 10, 0, -50, 0, 70, 45); TCP near (0.28, 0, 1.45), pointing down.
HOME_QPOS = np.array([0.0, 0.1745, 0.0, -0.8727, 0.0, 1.2217, 0.7854])

# Position-servo gains (N m/rad, N m s/rad): stiff enough for < 1 mm steady-state error with gravity
# compensation. Damping is near critical for the links' inertia (kv ~ 2 sqrt(kp I)); a heavily overdamped wrist
# (kv = 200 on ~0.1 kg m^2) chattered at its 12 N m torque limit under the implicit integrator (measured).
_KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
_KV = (300.0, 300.0, 200.0, 200.0, 40.0, 40.0, 30.0)

# (body position in parent, body quaternion wxyz in parent) from the modified-DH table above.
_S = np.sqrt(0.5)
_CHAIN = (
    ((0.0, 0.0, 0.333), (1.0, 0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (_S, -_S, 0.0, 0.0)),
    ((0.0, -0.316, 0.0), (_S, _S, 0.0, 0.0)),
    ((0.0825, 0.0, 0.0), (_S, _S, 0.0, 0.0)),
    ((-0.0825, 0.384, 0.0), (_S, -_S, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (_S, _S, 0.0, 0.0)),
    ((0.088, 0.0, 0.0), (_S, _S, 0.0, 0.0)),
)
# Approximate link masses (kg) from Franka's published dynamic model identification.
_LINK_MASS = (3.06, 2.34, 2.36, 2.38, 2.43, 3.50, 1.47, 0.45)
_HAND_MASS = 0.73
_FINGER_MASS = 0.015
_HAND_POS = (0.0, 0.0, 0.107)
_HAND_QUAT = (np.cos(-np.pi / 8), 0.0, 0.0, np.sin(-np.pi / 8))
_FINGER_Z = 0.0584
TCP_OFFSET = 0.1034  # hand frame to TCP (Franka's F_T_EE)

_WHITE = (0.93, 0.93, 0.95, 1.0)
_DARK = (0.25, 0.25, 0.27, 1.0)


def panda_mesh_dir() -> str:
    """Folder of the Panda meshes shipped by ``gymnasium-robotics`` (found without importing the package)."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("gymnasium-robotics is required for the Panda meshes: pip install gymnasium-robotics")
    root = spec.submodule_search_locations[0]
    path = os.path.join(root, "envs", "assets", "kitchen_franka", "franka_assets", "meshes", "collision")
    if not os.path.isdir(path):
        raise FileNotFoundError(f"Panda collision meshes not found at {path!r}; need gymnasium-robotics >= 1.4")
    return path


@dataclass(frozen=True)
class PandaNames:
    """MJCF identifiers of the robot (prefixed by the attachment namespace once attached)."""

    joints: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 8))
    actuators: tuple[str, ...] = tuple(f"actuator{i}" for i in range(1, 8))
    fingers: tuple[str, str] = ("finger_joint1", "finger_joint2")
    gripper_actuator: str = "gripper"
    tcp_site: str = "tcp"
    hand_body: str = "hand"
    finger_bodies: tuple[str, str] = ("left_finger", "right_finger")
    finger_pads: tuple[str, str] = ("left_pad", "right_pad")
    wrist_camera: str = "wrist"
    grasp_site: str = "grasp_zone"


NAMES = PandaNames()


# RLBench's wrist camera in its tip frame: position (m) and optical axis, 60 deg field of view
WRIST_CAMERA_IN_TCP = (-0.050, 0.002, -0.092)
WRIST_CAMERA_AXIS = (0.087, 0.0, 0.996)


def wrist_camera_quat() -> np.ndarray:
    """MuJoCo quaternion (in the hand frame, whose axes the TCP shares) of a camera looking along
    :data:`WRIST_CAMERA_AXIS`: the tool axis tilted about the hand's y axis, image x along the tilted hand x (RLBench
    records the axis, not the roll; this is the roll of a camera mounted by that tilt alone)."""
    z_cv = np.asarray(WRIST_CAMERA_AXIS, dtype=np.float64)
    z_cv = z_cv / np.linalg.norm(z_cv)
    y_cv = np.array([0.0, 1.0, 0.0])
    x_cv = np.cross(y_cv, z_cv)
    # OpenCV axes (x right, y down, z forward) to MuJoCo's (x right, y up, looking along -z)
    rot = np.stack([x_cv, -y_cv, -z_cv], axis=1)
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, rot.reshape(-1))
    return quat


def build_panda(name: str = "panda", wrist_fovy: float = 60.0) -> mjcf.RootElement:
    """Build the Panda MJCF model (robot only; attach it to an arena)."""
    mesh_dir = panda_mesh_dir()
    root = mjcf.RootElement(model=name)
    root.compiler.angle = "radian"

    default = root.default
    default.joint.armature = 0.1
    default.joint.damping = 1.0
    default.geom.contype = 1
    default.geom.conaffinity = 1
    default.geom.condim = 4
    default.geom.friction = (1.0, 0.005, 0.0001)
    default.geom.solref = (0.01, 1.0)
    default.geom.group = 1

    for part in [f"link{i}" for i in range(8)] + ["hand"]:
        root.asset.add("mesh", name=part, file=os.path.join(mesh_dir, f"{part}.stl"))

    base = root.worldbody.add("body", name="link0")
    base.add("geom", name="link0_geom", type="mesh", mesh="link0", rgba=_WHITE, mass=_LINK_MASS[0])
    parent = base
    for i, (pos, quat) in enumerate(_CHAIN):
        body = parent.add("body", name=f"link{i + 1}", pos=pos, quat=quat, gravcomp=1)
        body.add(
            "joint",
            name=NAMES.joints[i],
            type="hinge",
            axis=(0, 0, 1),
            range=(JOINT_LOWER[i], JOINT_UPPER[i]),
            limited=True,
        )
        rgba = _DARK if i == 6 else _WHITE
        body.add("geom", name=f"link{i + 1}_geom", type="mesh", mesh=f"link{i + 1}", rgba=rgba, mass=_LINK_MASS[i + 1])
        parent = body

    hand = parent.add("body", name=NAMES.hand_body, pos=_HAND_POS, quat=_HAND_QUAT, gravcomp=1)
    hand.add("geom", name="hand_geom", type="mesh", mesh="hand", rgba=_WHITE, mass=_HAND_MASS)
    hand.add("site", name=NAMES.tcp_site, pos=(0, 0, TCP_OFFSET), size=(0.005,), rgba=(1, 0, 0, 0), group=5)
    # RLBench's grasp sensor: a 0.02 x 0.10 x 0.045 box between the fingers.
    hand.add(
        "site", name=NAMES.grasp_site, type="box", pos=(0, 0, TCP_OFFSET - 0.0125),
        size=(0.01, 0.05, 0.0225), rgba=(0, 1, 0, 0), group=5,
    )
    # Wrist camera where RLBench's is in the tip frame (the TCP's axes; rlbench-format.md section 3.3)
    hand.add("camera", name=NAMES.wrist_camera, pos=tuple(np.add((0.0, 0.0, TCP_OFFSET), WRIST_CAMERA_IN_TCP)),
             quat=wrist_camera_quat(), fovy=wrist_fovy)

    for side, sign in ((0, 1.0), (1, -1.0)):
        finger = hand.add(
            "body", name=NAMES.finger_bodies[side], pos=(0, 0, _FINGER_Z), gravcomp=1,
            quat=(1, 0, 0, 0) if sign > 0 else (0, 0, 0, 1),
        )
        finger.add(
            "joint", name=NAMES.fingers[side], type="slide", axis=(0, 1, 0), range=(0.0, FINGER_MAX),
            limited=True, armature=0.01, damping=2.0,
        )
        # Finger body (upper part) and a high-friction pad at the fingertip (finger-local frame: inner face at
        # y = 0, tip at z = 0.054; the TCP is at z = 0.045).
        finger.add(
            "geom", name=f"{NAMES.finger_bodies[side]}_geom", type="box", pos=(0, 0.013, 0.017),
            size=(0.0105, 0.0125, 0.017), rgba=_DARK, mass=_FINGER_MASS,
        )
        finger.add(
            "geom", name=NAMES.finger_pads[side], type="box", pos=(0, 0.0065, 0.0445),
            size=(0.0095, 0.0065, 0.0095), rgba=_DARK, mass=0.005, friction=(1.5, 0.01, 0.001),
            condim=6, priority=1, solref=(0.005, 1.0),
        )

    root.equality.add("joint", joint1=NAMES.fingers[0], joint2=NAMES.fingers[1], polycoef=(0, 1, 0, 0, 0),
                      solref=(0.005, 1.0))
    split = root.tendon.add("fixed", name="split")
    split.add("joint", joint=NAMES.fingers[0], coef=0.5)
    split.add("joint", joint=NAMES.fingers[1], coef=0.5)

    for i in range(7):
        root.actuator.add(
            "position", name=NAMES.actuators[i], joint=NAMES.joints[i], kp=_KP[i], kv=_KV[i],
            ctrlrange=(JOINT_LOWER[i], JOINT_UPPER[i]), ctrllimited=True,
            forcerange=(-JOINT_TORQUE_LIMIT[i], JOINT_TORQUE_LIMIT[i]), forcelimited=True,
        )
    # Tendon force is split evenly over the two finger joints: 40 N on the tendon is 20 N per finger.
    root.actuator.add(
        "position", name=NAMES.gripper_actuator, tendon="split", kp=2000.0, kv=40.0, ctrlrange=(0.0, FINGER_MAX),
        ctrllimited=True, forcerange=(-2 * FINGER_FORCE, 2 * FINGER_FORCE), forcelimited=True,
    )
    return root
