"""Inverse kinematics for the Panda TCP with mink (differential IK on a QP).

Two uses:
- :meth:`PandaIK.solve` — converge to one goal pose (frame task + posture regularization toward the home
  configuration + joint limits), from the current configuration, restarting from home if that fails.
- :meth:`PandaIK.track` — follow a sequence of Cartesian poses (a path), optionally with mink's
  ``CollisionAvoidanceLimit`` between the robot's distal geoms and the table/static props, returning the joint
  path. Every non-arm degree of freedom (fingers, free objects, articulated props) is frozen by an equality
  constraint so the QP only moves the arm.

``mink.Configuration`` owns its own ``MjData``; the simulator's state is copied in before each solve, so IK never
touches the physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from ..geometry import quat_angle_deg
from .robot import HOME_QPOS, JOINT_VELOCITY_LIMIT

SOLVER = "daqp"  # the QP solver mink installs by default
# (numpy ints compare equal to mujoco enums with ==, but `in` on a tuple of enums is always False)
_LIMITABLE = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


@dataclass
class IKResult:
    q: np.ndarray  # arm joint angles [7]
    converged: bool
    pos_error: float  # metres
    rot_error: float  # degrees
    iterations: int
    path_error: float = 0.0  # metres, largest TCP deviation from the intermediate poses of a tracked path


class PandaIK:
    """mink IK for the 7 arm joints of a Panda inside a full scene model."""

    def __init__(
        self,
        model: mujoco.MjModel,
        arm_joints: list[str],
        tcp_site: str,
        robot_collision_geoms: list[int] | None = None,
        obstacle_geoms: list[int] | None = None,
        posture_cost: float = 1e-3,
        pos_tolerance: float = 5e-4,
        rot_tolerance_deg: float = 0.3,
    ):
        self.model = model
        self.configuration = mink.Configuration(model)
        self.tcp_site = tcp_site
        self.arm_qpos = np.array([model.jnt_qposadr[model.joint(j).id] for j in arm_joints])
        self.arm_dofs = np.array([model.jnt_dofadr[model.joint(j).id] for j in arm_joints])
        frozen = sorted(set(range(model.nv)) - set(self.arm_dofs.tolist()))
        self.constraints = [mink.DofFreezingTask(model, dof_indices=frozen)] if frozen else []
        self.frame_task = mink.FrameTask(tcp_site, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-2)
        self.posture_task = mink.PostureTask(model, cost=posture_cost)
        self.pos_tolerance = pos_tolerance
        self.rot_tolerance = rot_tolerance_deg
        self._q_lower = np.full(model.nq, -np.inf)
        self._q_upper = np.full(model.nq, np.inf)
        for j in range(model.njnt):
            if model.jnt_limited[j] and int(model.jnt_type[j]) in _LIMITABLE:
                a = model.jnt_qposadr[j]
                self._q_lower[a], self._q_upper[a] = model.jnt_range[j]
        self.limits = [mink.ConfigurationLimit(model)]
        self.path_limits = self.limits + [
            mink.VelocityLimit(model, {j: v for j, v in zip(arm_joints, JOINT_VELOCITY_LIMIT, strict=True)})
        ]
        self.collision_limit = None
        if robot_collision_geoms and obstacle_geoms:
            self.collision_limit = mink.CollisionAvoidanceLimit(
                model,
                geom_pairs=[(list(robot_collision_geoms), list(obstacle_geoms))],
                minimum_distance_from_collisions=0.01,
                collision_detection_distance=0.06,
                gain=0.85,
            )

    # ------------------------------------------------------------------------------------------
    def _set_state(self, qpos_full: np.ndarray) -> None:
        # Contacts can push a joint a hair past its range (e.g. closed fingers); the limit QP would then be
        # infeasible (also exactly at a bound, measured with daqp), so the IK works on a copy clipped just inside.
        q = np.clip(qpos_full, self._q_lower + 1e-5, self._q_upper - 1e-5)
        self.configuration.update(q)
        q = q.copy()
        q[self.arm_qpos] = HOME_QPOS
        self.posture_task.set_target(q)

    def _errors(self, pos: np.ndarray, quat: np.ndarray) -> tuple[float, float]:
        T = self.configuration.get_transform_frame_to_world(self.tcp_site, "site")
        p_err = float(np.linalg.norm(T.translation() - pos))
        r_err = float(quat_angle_deg(T.rotation().wxyz, quat))
        return p_err, r_err

    def _iterate(self, pos, quat, iters, dt, limits, tol_pos, tol_rot) -> tuple[bool, int]:
        self.frame_task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(np.asarray(quat)), np.asarray(pos)))
        tasks = [self.frame_task, self.posture_task]
        for it in range(iters):
            p_err, r_err = self._errors(pos, quat)
            if p_err <= tol_pos and r_err <= tol_rot:
                return True, it
            try:
                v = mink.solve_ik(self.configuration, tasks, dt, SOLVER, damping=1e-3, limits=limits,
                                  constraints=self.constraints)
            except mink.exceptions.NoSolutionFound:
                return False, it
            if not np.all(np.isfinite(v)):
                return False, it
            self.configuration.integrate_inplace(v, dt)
        p_err, r_err = self._errors(pos, quat)
        return (p_err <= tol_pos and r_err <= tol_rot), iters

    # ------------------------------------------------------------------------------------------
    def solve(self, qpos_full: np.ndarray, pos, quat, max_iters: int = 200, restarts: bool = True) -> IKResult:
        """Converge to a goal TCP pose from the current full configuration (restart from home if needed)."""
        total = 0
        starts = [qpos_full.copy()]
        if restarts:
            home = qpos_full.copy()
            home[self.arm_qpos] = HOME_QPOS
            starts.append(home)
        best = None
        for q0 in starts:
            self._set_state(q0)
            ok, it = self._iterate(pos, quat, max_iters, 0.1, self.limits, self.pos_tolerance, self.rot_tolerance)
            total += it
            p_err, r_err = self._errors(pos, quat)
            res = IKResult(self.configuration.q[self.arm_qpos].copy(), ok, p_err, r_err, total)
            if ok:
                return res
            if best is None or p_err + 0.01 * r_err < best.pos_error + 0.01 * best.rot_error:
                best = res
        best.iterations = total
        return best

    def track(self, qpos_full: np.ndarray, poses: list[tuple[np.ndarray, np.ndarray]], avoid_collisions: bool,
              iters_per_pose: int = 4, final_iters: int = 200) -> tuple[np.ndarray, IKResult]:
        """Follow Cartesian poses; returns the joint path [N, 7] and the result at the last pose."""
        self._set_state(qpos_full)
        limits = list(self.limits)
        if avoid_collisions and self.collision_limit is not None:
            limits.append(self.collision_limit)
        path = []
        total = 0
        worst = 0.0
        for pos, quat in poses[:-1]:
            # Loose tolerance along the way: the path only needs to stay close to the line.
            _, it = self._iterate(pos, quat, iters_per_pose, 0.1, limits, 2e-3, 1.5)
            total += it
            worst = max(worst, self._errors(pos, quat)[0])
            path.append(self.configuration.q[self.arm_qpos].copy())
        pos, quat = poses[-1]
        ok, it = self._iterate(pos, quat, final_iters, 0.1, limits, self.pos_tolerance, self.rot_tolerance)
        total += it
        path.append(self.configuration.q[self.arm_qpos].copy())
        p_err, r_err = self._errors(pos, quat)
        return np.asarray(path), IKResult(path[-1], ok, p_err, r_err, total, max(worst, p_err))
