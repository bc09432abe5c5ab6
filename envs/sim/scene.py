"""A thin, task-facing view of one compiled scene: name lookups, poses, contacts and success primitives.

Tasks never touch raw MuJoCo indices; they call these helpers with the MJCF names they declared. The success
primitives reproduce RLBench's semantics (``rlbench-tasks.md`` §G):

- :meth:`Sim.overlaps` — ``DetectedCondition``: true if any part of the object lies inside the sensor volume
  (oriented-box overlap of each collision/visual geom's bounding box against the sensor box, separating axis test);
- :meth:`Sim.joint_turned` — ``JointCondition``: ``|q - q0| > threshold``;
- :meth:`Sim.nothing_grasped` — ``NothingGrasped``: the gripper is commanded open and no finger pad touches the object.
"""

from __future__ import annotations

from functools import cached_property

import mujoco
import numpy as np
from dm_control import mjcf

from ..geometry import quat_multiply, quat_to_matrix
from .robot import NAMES as PANDA

ROBOT_PREFIX = "panda/"


class Sim:
    """Helpers over an ``mjcf.Physics`` (raw model/data in ``self.model``/``self.data``)."""

    def __init__(self, physics: mjcf.Physics):
        self.physics = physics
        self.model: mujoco.MjModel = physics.model.ptr
        self.data: mujoco.MjData = physics.data.ptr
        self.gripper_open_cmd = 1
        self.initial_joint_qpos: dict[str, float] = {}

    # --- ids ---------------------------------------------------------------------------------
    def _id(self, kind: mujoco.mjtObj, name: str) -> int:
        i = mujoco.mj_name2id(self.model, kind, name)
        if i < 0:
            raise KeyError(f"{kind.name[6:].lower()} {name!r} is not in the scene")
        return i

    def body_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_BODY, name)

    def site_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_SITE, name)

    def joint_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_JOINT, name)

    def geom_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_GEOM, name)

    def body_geoms(self, body: str, subtree: bool = True) -> list[int]:
        root = self.body_id(body)
        bodies = {root}
        if subtree:
            for b in range(self.model.nbody):
                p = b
                while p > 0:
                    if p == root:
                        bodies.add(b)
                        break
                    p = self.model.body_parentid[p]
        return [g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] in bodies]

    def geoms_with_prefix(self, prefix: str) -> list[int]:
        return [g for g in range(self.model.ngeom)
                if (mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith(prefix)]

    # --- robot -------------------------------------------------------------------------------
    @cached_property
    def arm_qpos_adr(self) -> np.ndarray:
        return np.array([self.model.jnt_qposadr[self.joint_id(ROBOT_PREFIX + j)] for j in PANDA.joints])

    @cached_property
    def arm_dof_adr(self) -> np.ndarray:
        return np.array([self.model.jnt_dofadr[self.joint_id(ROBOT_PREFIX + j)] for j in PANDA.joints])

    @cached_property
    def finger_qpos_adr(self) -> np.ndarray:
        return np.array([self.model.jnt_qposadr[self.joint_id(ROBOT_PREFIX + j)] for j in PANDA.fingers])

    @cached_property
    def finger_dof_adr(self) -> np.ndarray:
        return np.array([self.model.jnt_dofadr[self.joint_id(ROBOT_PREFIX + j)] for j in PANDA.fingers])

    @cached_property
    def arm_actuators(self) -> np.ndarray:
        return np.array([self._id(mujoco.mjtObj.mjOBJ_ACTUATOR, ROBOT_PREFIX + a) for a in PANDA.actuators])

    @cached_property
    def gripper_actuator(self) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_ACTUATOR, ROBOT_PREFIX + PANDA.gripper_actuator)

    @cached_property
    def tcp_site(self) -> int:
        return self.site_id(ROBOT_PREFIX + PANDA.tcp_site)

    @cached_property
    def robot_geoms(self) -> list[int]:
        return self.geoms_with_prefix(ROBOT_PREFIX)

    @cached_property
    def task_geoms(self) -> list[int]:
        """The visible geoms of the task's props: neither the robot's, the table's nor the world body's (floor)."""
        m = self.model
        robot, table = set(self.robot_geoms), self.body_id("table")
        return [g for g in range(m.ngeom)
                if m.geom_bodyid[g] != 0 and g not in robot and m.geom_bodyid[g] != table
                and m.geom_rgba[g][3] > 0 and m.geom_group[g] < 3]

    @cached_property
    def pad_geoms(self) -> tuple[int, int]:
        return tuple(self.geom_id(ROBOT_PREFIX + p) for p in PANDA.finger_pads)

    def arm_qpos(self) -> np.ndarray:
        return self.data.qpos[self.arm_qpos_adr].copy()

    def arm_qvel(self) -> np.ndarray:
        return self.data.qvel[self.arm_dof_adr].copy()

    def finger_qpos(self) -> np.ndarray:
        return self.data.qpos[self.finger_qpos_adr].copy()

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pos = self.data.site_xpos[self.tcp_site].copy()
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, self.data.site_xmat[self.tcp_site])
        return pos, (quat if quat[0] >= 0 else -quat)

    # --- bodies, joints, appearance ----------------------------------------------------------
    def body_pose(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        i = self.body_id(body)
        return self.data.xpos[i].copy(), self.data.xquat[i].copy()

    def set_body_pose(self, body: str, pos, quat=None) -> None:
        """Move a static (joint-less) body by editing the model; call :meth:`forward` afterwards."""
        i = self.body_id(body)
        self.model.body_pos[i] = pos
        if quat is not None:
            self.model.body_quat[i] = quat

    def free_joint_adr(self, body: str) -> int:
        b = self.body_id(body)
        j = self.model.body_jntadr[b]
        if j < 0 or self.model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"body {body!r} has no free joint")
        return j

    def set_free_pose(self, body: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        j = self.free_joint_adr(body)
        a, d = self.model.jnt_qposadr[j], self.model.jnt_dofadr[j]
        self.data.qpos[a:a + 3] = pos
        self.data.qpos[a + 3:a + 7] = np.asarray(quat) / np.linalg.norm(quat)
        self.data.qvel[d:d + 6] = 0.0

    def joint_qpos(self, joint: str) -> float:
        return float(self.data.qpos[self.model.jnt_qposadr[self.joint_id(joint)]])

    def set_joint_qpos(self, joint: str, value: float) -> None:
        j = self.joint_id(joint)
        self.data.qpos[self.model.jnt_qposadr[j]] = value
        self.data.qvel[self.model.jnt_dofadr[j]] = 0.0

    def set_geom_rgba(self, geoms: str | list[int], rgba) -> None:
        ids = self.geoms_with_prefix(geoms) if isinstance(geoms, str) else geoms
        if not ids:
            raise KeyError(f"no geom matches {geoms!r}")
        c = np.asarray(rgba, dtype=np.float64)
        c = np.concatenate([c, [1.0]]) if c.size == 3 else c
        for g in ids:
            self.model.geom_rgba[g] = c

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)

    # --- frames ------------------------------------------------------------------------------
    def site_pose(self, site: str) -> tuple[np.ndarray, np.ndarray]:
        i = self.site_id(site)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, self.data.site_xmat[i])
        return self.data.site_xpos[i].copy(), quat

    @staticmethod
    def compose(parent_pos, parent_quat, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
        """Pose of a child given in the parent's frame, expressed in the world."""
        world_pos = np.asarray(parent_pos) + quat_to_matrix(parent_quat) @ np.asarray(pos, dtype=np.float64)
        return world_pos, quat_multiply(parent_quat, quat)

    # --- success primitives ------------------------------------------------------------------
    def _geom_obb(self, g: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-frame oriented bounding box (center, rotation, half sizes) of a geom."""
        aabb = self.model.geom_aabb[g]  # local centre (3) and half sizes (3)
        rot = self.data.geom_xmat[g].reshape(3, 3)
        center = self.data.geom_xpos[g] + rot @ aabb[:3]
        return center, rot, aabb[3:].copy()

    def _site_obb(self, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.model.site_type[s] != mujoco.mjtGeom.mjGEOM_BOX:
            raise ValueError("sensor sites must be boxes")
        return self.data.site_xpos[s].copy(), self.data.site_xmat[s].reshape(3, 3), self.model.site_size[s].copy()

    @staticmethod
    def obb_overlap(a, b) -> bool:
        """Separating-axis test for two oriented boxes given as (center, rotation, half sizes)."""
        ca, ra, ha = a
        cb, rb, hb = b
        axes = [ra[:, i] for i in range(3)] + [rb[:, i] for i in range(3)]
        axes += [np.cross(ra[:, i], rb[:, j]) for i in range(3) for j in range(3)]
        d = cb - ca
        for ax in axes:
            n = np.linalg.norm(ax)
            if n < 1e-9:
                continue
            ax = ax / n
            ra_proj = np.sum(ha * np.abs(ra.T @ ax))
            rb_proj = np.sum(hb * np.abs(rb.T @ ax))
            if abs(d @ ax) > ra_proj + rb_proj:
                return False
        return True

    def overlaps(self, body: str, sensor_site: str) -> bool:
        """RLBench DetectedCondition: any geom of ``body`` (and its subtree) overlaps the sensor box."""
        sensor = self._site_obb(self.site_id(sensor_site))
        return any(self.obb_overlap(self._geom_obb(g), sensor) for g in self.body_geoms(body))

    def contains_point(self, sensor_site: str, point) -> bool:
        c, r, h = self._site_obb(self.site_id(sensor_site))
        local = r.T @ (np.asarray(point) - c)
        return bool(np.all(np.abs(local) <= h))

    def joint_turned(self, joint: str, threshold: float) -> bool:
        """RLBench JointCondition: ``|q - q0| > threshold`` with q0 recorded at episode start."""
        q0 = self.initial_joint_qpos.get(joint, 0.0)
        return bool(abs(self.joint_qpos(joint) - q0) > threshold)

    def in_contact(self, geoms_a, geoms_b) -> bool:
        a, b = set(geoms_a), set(geoms_b)
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            if (c.geom1 in a and c.geom2 in b) or (c.geom1 in b and c.geom2 in a):
                return True
        return False

    def grasping(self, body: str) -> bool:
        """Both finger pads touch the object (a real friction grasp)."""
        geoms = self.body_geoms(body)
        left, right = self.pad_geoms
        finger_left = self.body_geoms(ROBOT_PREFIX + PANDA.finger_bodies[0])
        finger_right = self.body_geoms(ROBOT_PREFIX + PANDA.finger_bodies[1])
        return self.in_contact(finger_left + [left], geoms) and self.in_contact(finger_right + [right], geoms)

    def nothing_grasped(self, body: str) -> bool:
        """RLBench NothingGrasped for one object: the gripper is commanded open and does not hold it."""
        return self.gripper_open_cmd == 1 and not self.grasping(body)
