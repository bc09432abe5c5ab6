"""Keyframe execution: IK, Cartesian path, servo tracking, gripper actuation, settling and dense recording.

One keyframe action is a TCP goal pose plus a gripper state and a path mode (RLBench's
``EndEffectorPoseViaPlanning`` + ``Discrete`` gripper, "arm then gripper"):

1. The goal must lie inside the scene bounds (else ``out_of_workspace``; nothing moves).
2. A Cartesian path from the current TCP pose to the goal: a straight line (position lerp, orientation slerp)
   when ``ignore_collisions=1``; when ``ignore_collisions=0`` a lift / traverse / descend polyline whose height
   clears the static obstacles in the corridor, tracked by mink with collision-avoidance limits against the
   table and static props. If no collision-aware path reaches the goal, fall back to the straight path, as
   RLBench's planner retries with collisions ignored.
3. The joint path is time-parameterized (nominal joint and TCP speeds, trapezoidal speed profile with short
   ramps) and tracked by the position servos with velocity feed-forward, then held until the arm settles.
4. If the gripper state changes, the finger target ramps at 0.1 m/s (the Panda gripper's speed) and the arm
   holds still until the fingers stop (on the object, or fully open/closed).

Failures never raise: IK that cannot reach the goal sets ``ik_failed`` (nothing moves), a physics blow-up
restores the pre-keyframe state and sets ``unstable``, not settling in time sets ``exec_timeout``.

While executing, the state is recorded about every ``record_dt`` seconds of simulated motion (RLBench records one
frame per 50 ms simulation step), plus one frame when the arm has settled at the goal; the settling itself and the
gripper actuation are not recorded (RLBench records one frame after the gripper actuation).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..geometry import SCENE_BOUNDS, in_bounds, quat_angle_deg
from .ik import PandaIK
from .robot import FINGER_MAX, JOINT_LOWER, JOINT_UPPER, JOINT_VELOCITY_LIMIT
from .scene import Sim
from .task import Keyframe

_W = mujoco.mjtWarning
_BLOWUP_WARNINGS = (_W.mjWARN_BADQPOS, _W.mjWARN_BADQVEL, _W.mjWARN_BADQACC)


@dataclass
class ExecutionConfig:
    record_dt: float = 0.05  # s between recorded frames (RLBench: one frame per 50 ms step)
    control_substeps: int = 5  # physics steps between servo target updates (10 ms at dt = 2 ms)
    joint_speed: float = 1.6  # rad/s cruise speed of the fastest joint (Franka limits: 2.175 / 2.61)
    tcp_speed: float = 0.5  # m/s cruise TCP speed on collision-aware (free-space) paths
    # Straight ``ignore_collisions`` moves are the contact moves (push, pull, insert, place); faster pushes kicked
    # objects centimetres past the gripper (measured on slide_block), so they cruise slower.
    contact_tcp_speed: float = 0.2
    ramp_time: float = 0.1  # s acceleration / deceleration ramps of the speed profile
    path_step_m: float = 0.02  # Cartesian path resolution for IK tracking
    path_step_deg: float = 8.0
    lift_clearance: float = 0.06  # m the TCP keeps above static obstacles on collision-aware paths
    obstacle_margin: float = 0.08  # m added around obstacles' footprints when testing the corridor
    settle_velocity: float = 0.02  # rad/s: the arm counts as settled below this joint speed
    max_settle_time: float = 1.5  # s
    gripper_speed: float = 0.1  # m/s finger target ramp
    max_gripper_time: float = 1.2  # s
    max_motion_time: float = 10.0  # s of simulated motion per keyframe
    blowup_velocity: float = 1e3  # |qvel| above this counts as a physics blow-up
    magic_grasp: bool = False  # RLBench-style attach of graspables on close (off: grasps hold by friction)


@dataclass
class Outcome:
    ik_failed: bool = False
    out_of_workspace: bool = False
    unstable: bool = False
    exec_timeout: bool = False
    collision_fallback: bool = False  # collision-aware path not found; executed the straight path
    pos_error: float = float("nan")  # m, reached TCP vs goal
    rot_error: float = float("nan")  # deg
    sim_time: float = 0.0
    wall_time: float = 0.0
    ik_iterations: int = 0


@dataclass
class Recording:
    """Dense trajectory at ``record_dt`` (lists of per-frame arrays; see :meth:`as_arrays`)."""

    time: list = field(default_factory=list)
    joint_positions: list = field(default_factory=list)
    joint_velocities: list = field(default_factory=list)
    finger_positions: list = field(default_factory=list)
    gripper_open: list = field(default_factory=list)
    tcp_pose: list = field(default_factory=list)
    keyframe_end: list = field(default_factory=list)  # True on the frame where a commanded keyframe ended

    def __len__(self) -> int:
        return len(self.time)

    def append(self, sim: Sim, keyframe_end: bool = False) -> None:
        pos, quat = sim.tcp_pose()
        self.time.append(float(sim.data.time))
        self.joint_positions.append(sim.arm_qpos())
        self.joint_velocities.append(sim.arm_qvel())
        self.finger_positions.append(sim.finger_qpos())
        self.gripper_open.append(int(sim.gripper_open_cmd))
        self.tcp_pose.append(np.concatenate([pos, quat]))
        self.keyframe_end.append(bool(keyframe_end))

    def mark_keyframe_end(self) -> None:
        if self.keyframe_end:
            self.keyframe_end[-1] = True

    def as_arrays(self) -> dict[str, np.ndarray]:
        return {
            "time": np.asarray(self.time, dtype=np.float64),
            "joint_positions": np.asarray(self.joint_positions, dtype=np.float32).reshape(-1, 7),
            "joint_velocities": np.asarray(self.joint_velocities, dtype=np.float32).reshape(-1, 7),
            "finger_positions": np.asarray(self.finger_positions, dtype=np.float32).reshape(-1, 2),
            "gripper_open": np.asarray(self.gripper_open, dtype=np.int64),
            "tcp_pose": np.asarray(self.tcp_pose, dtype=np.float32).reshape(-1, 7),
            "keyframe_end": np.asarray(self.keyframe_end, dtype=bool),
        }


def _slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    return (np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1) / np.sin(theta)


def _inside_xy(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return bool(np.all(p[:2] >= lo) and np.all(p[:2] <= hi))


def sample_segment(p0, q0, p1, q1, step_m: float, step_deg: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Poses along a straight segment (excluding the start), spaced by ``step_m`` and ``step_deg``."""
    n = int(np.ceil(max(np.linalg.norm(p1 - p0) / step_m, quat_angle_deg(q0, q1) / step_deg, 1.0)))
    return [(p0 + (p1 - p0) * (k / n), _slerp(q0, q1, k / n)) for k in range(1, n + 1)]


def trapezoid_progress(t: np.ndarray, total: float, ramp: float) -> tuple[np.ndarray, np.ndarray]:
    """Progress ``s(t)`` along a path of length ``total`` (in cruise-seconds) and its rate ``ds/dt``.

    Unit cruise rate with linear ramps of duration ``ramp``; paths shorter than ``ramp`` get a triangular
    profile with the same acceleration and a lower peak. See :func:`motion_duration` for the end time.
    """
    t = np.asarray(t, dtype=np.float64)
    if total <= 0:
        return np.zeros_like(t), np.zeros_like(t)
    duration = motion_duration(total, ramp)
    if total >= ramp:
        t_up, t_down, peak = ramp, total, 1.0
    else:
        t_up = t_down = 0.5 * duration
        peak = t_up / ramp
    acc = 1.0 / ramp
    s = np.where(
        t < t_up,
        0.5 * acc * t**2,
        np.where(t < t_down, 0.5 * acc * t_up**2 + peak * (t - t_up), total - 0.5 * acc * (duration - t) ** 2),
    )
    v = np.where(t < t_up, acc * t, np.where(t < t_down, peak, acc * (duration - t)))
    return np.clip(s, 0.0, total), np.clip(v, 0.0, None)


def motion_duration(total: float, ramp: float) -> float:
    """End time of the speed profile of :func:`trapezoid_progress`."""
    if total <= 0:
        return 0.0
    return total + ramp if total >= ramp else 2.0 * np.sqrt(total * ramp)


class KeyframeExecutor:
    """Executes keyframe actions on a :class:`Sim` and records the dense trajectory."""

    def __init__(self, sim: Sim, ik: PandaIK, obstacle_geoms: list[int], config: ExecutionConfig | None = None,
                 bounds=SCENE_BOUNDS):
        self.sim = sim
        self.ik = ik
        self.config = config or ExecutionConfig()
        self.bounds = np.asarray(bounds, dtype=np.float64)
        self.obstacle_geoms = list(obstacle_geoms)
        self.recording = Recording()
        self.on_record = None  # optional callback(frame_index) after each recorded frame
        m = sim.model
        self._dt = m.opt.timestep
        self._kp = m.actuator_gainprm[sim.arm_actuators, 0].copy()
        self._kv = -m.actuator_biasprm[sim.arm_actuators, 2].copy()
        self._graspable_welds: dict[str, int] = {}
        self._blowup_warnings = 0

    # --- helpers -----------------------------------------------------------------------------
    def _record(self, keyframe_end: bool = False) -> None:
        self.recording.append(self.sim, keyframe_end)
        if self.on_record is not None:
            self.on_record(len(self.recording) - 1)

    def _set_arm_target(self, q: np.ndarray, qdot: np.ndarray) -> None:
        # Velocity feed-forward through the position servo: kp (q_ref + kv/kp qdot_ref - q) - kv qdot
        # = kp (q_ref - q) + kv (qdot_ref - qdot), i.e. PD tracking without the damping lag.
        target = q + (self._kv / self._kp) * qdot
        self.sim.data.ctrl[self.sim.arm_actuators] = np.clip(target, JOINT_LOWER, JOINT_UPPER)

    def _step(self, n: int) -> bool:
        """Advance ``n`` physics steps; False on a physics blow-up (NaN/inf, runaway velocity, bad QACC)."""
        d = self.sim.data
        mujoco.mj_step(self.sim.model, d, nstep=n)
        # MuJoCo resets the data itself on NaN/inf (warning BADQPOS/BADQVEL/BADQACC), so count the warnings.
        warnings = self._instability_warnings()
        bad = warnings > self._blowup_warnings
        self._blowup_warnings = warnings
        if bad or not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            return False
        return float(np.max(np.abs(d.qvel))) < self.config.blowup_velocity

    def _instability_warnings(self) -> int:
        w = self.sim.data.warning
        return sum(int(w[k].number) for k in _BLOWUP_WARNINGS)

    def obstacle_top_in_corridor(self, p0: np.ndarray, p1: np.ndarray) -> float:
        """Highest top of static obstacles whose (margin-grown) footprint meets the segment p0-p1 in xy.

        Obstacles whose footprint contains the start or goal are skipped: the TCP is inside or on them and
        must be allowed to leave or enter (e.g. a drawer or a shelf).
        """
        m, d = self.sim.model, self.sim.data
        top = -np.inf
        margin = self.config.obstacle_margin
        for g in self.obstacle_geoms:
            c = d.geom_xpos[g]
            r = d.geom_xmat[g].reshape(3, 3)
            aabb = m.geom_aabb[g]
            center = c + r @ aabb[:3]
            half = np.abs(r) @ aabb[3:]  # world AABB half sizes of the local box
            lo, hi = center[:2] - half[:2] - margin, center[:2] + half[:2] + margin
            if _inside_xy(p0, lo, hi) or _inside_xy(p1, lo, hi):
                continue
            # segment vs box in xy (sampled; obstacles are much larger than the sampling step)
            if any(_inside_xy(p0 + u * (p1 - p0), lo, hi) for u in np.linspace(0.0, 1.0, 25)):
                top = max(top, center[2] + half[2])
        return top

    def plan_cartesian(self, kf: Keyframe, avoid_collisions: bool, start=None) -> list[tuple[np.ndarray, np.ndarray]]:
        """Cartesian poses from ``start`` (default: the current TCP pose) to the keyframe goal."""
        c = self.config
        p0, q0 = start if start is not None else self.sim.tcp_pose()
        p1, q1 = kf.position, kf.quaternion
        if not avoid_collisions:
            return sample_segment(p0, q0, p1, q1, c.path_step_m, c.path_step_deg)
        # Lift (only if the start is below the safe height), traverse to above the goal, descend. A start above
        # the safe height goes straight (diagonally) to the point above the goal.
        top = self.obstacle_top_in_corridor(p0, p1)
        z_safe = max(p1[2], top + c.lift_clearance)
        way = [(p0, q0)]
        if z_safe > p0[2] + 1e-3:
            way.append((np.array([p0[0], p0[1], z_safe]), q0))
        if z_safe > p1[2] + 1e-3:
            way.append((np.array([p1[0], p1[1], z_safe]), q1))
        way.append((p1, q1))
        poses = []
        for (pa, qa), (pb, qb) in zip(way[:-1], way[1:], strict=True):
            poses += sample_segment(pa, qa, pb, qb, c.path_step_m, c.path_step_deg)
        return poses

    # --- execution ---------------------------------------------------------------------------
    def execute(self, kf: Keyframe) -> Outcome:
        wall0 = time.perf_counter()
        out = Outcome()
        sim = self.sim
        t0 = float(sim.data.time)
        if not bool(in_bounds(kf.position, self.bounds)):
            out.out_of_workspace = True
            self._finish(out, kf, t0, wall0)
            return out
        state = self._save_state()
        qpos_full = sim.data.qpos.copy()
        q_start = sim.arm_qpos()

        path, res = self.ik.track(qpos_full, self.plan_cartesian(kf, not kf.ignore_collisions),
                                  avoid_collisions=not kf.ignore_collisions)
        out.ik_iterations += res.iterations
        if not res.converged and not kf.ignore_collisions:
            path, res = self.ik.track(qpos_full, self.plan_cartesian(kf, False), avoid_collisions=False)
            out.ik_iterations += res.iterations
            out.collision_fallback = True
        if not res.converged:
            # Distinguish an unreachable goal from a path the tracker could not follow.
            goal = self.ik.solve(qpos_full, kf.position, kf.quaternion)
            out.ik_iterations += goal.iterations
            if not goal.converged:
                out.ik_failed = True
                self._finish(out, kf, t0, wall0)
                return out
            path = np.linspace(q_start, goal.q, 20)[1:]  # joint-space fallback to a reachable goal

        ok = self._run_joint_path(np.vstack([q_start, path]), kf)
        if ok:
            ok, settled = self._settle()
            out.exec_timeout |= not settled
        if ok and int(kf.gripper_open) != sim.gripper_open_cmd:
            ok, done = self._actuate_gripper(int(kf.gripper_open))
            out.exec_timeout |= not done
            if ok:  # records the one frame after the actuation
                ok, settled = self._settle()
                out.exec_timeout |= not settled
        if not ok:
            self._restore_state(state)
            out.unstable = True
        self.recording.mark_keyframe_end()
        self._finish(out, kf, t0, wall0)
        return out

    def _finish(self, out: Outcome, kf: Keyframe, t0: float, wall0: float) -> None:
        pos, quat = self.sim.tcp_pose()
        out.pos_error = float(np.linalg.norm(pos - kf.position))
        out.rot_error = float(quat_angle_deg(quat, kf.quaternion))
        out.sim_time = float(self.sim.data.time) - t0
        out.wall_time = time.perf_counter() - wall0

    def _run_joint_path(self, q_path: np.ndarray, kf: Keyframe) -> bool:
        c = self.config
        dq = np.abs(np.diff(q_path, axis=0))
        tcp = self._fk_positions(q_path)
        tcp_speed = c.contact_tcp_speed if kf.ignore_collisions else c.tcp_speed
        seg = np.maximum.reduce([
            np.max(dq / np.minimum(c.joint_speed, JOINT_VELOCITY_LIMIT), axis=1),
            np.linalg.norm(np.diff(tcp, axis=0), axis=1) / tcp_speed,
            np.full(len(dq), 1e-6),
        ])
        knots = np.concatenate([[0.0], np.cumsum(seg)])
        total = float(knots[-1])
        duration = min(motion_duration(total, c.ramp_time), c.max_motion_time)
        control_dt = c.control_substeps * self._dt
        n_ctrl = int(np.ceil(duration / control_dt))
        # Frames evenly spaced over the motion (~record_dt apart, aligned to its start and end). The frame at the
        # end itself is recorded after settling (see _settle), so the only slow frame of a keyframe is its last.
        n_frames = max(1, int(round(duration / c.record_dt)))
        record_at = {int(round(duration * k / n_frames / control_dt)) for k in range(1, n_frames)}
        for k in range(1, n_ctrl + 1):
            t = min(k * control_dt, duration)
            s, ds = trapezoid_progress(np.array([t]), total, c.ramp_time)
            q_ref = np.array([np.interp(s[0], knots, q_path[:, j]) for j in range(7)])
            # dq/ds on the current segment times ds/dt
            i = int(np.clip(np.searchsorted(knots, s[0], side="right") - 1, 0, len(seg) - 1))
            qdot_ref = (q_path[i + 1] - q_path[i]) / seg[i] * ds[0]
            self._set_arm_target(q_ref, qdot_ref)
            if not self._step(c.control_substeps):
                return False
            if k in record_at:
                self._record()
        self._set_arm_target(q_path[-1], np.zeros(7))
        return True

    def _settle(self) -> tuple[bool, bool]:
        """Hold the last target until the arm is still; record one frame at rest. Returns (ok, settled)."""
        c = self.config
        n_max = int(np.ceil(c.max_settle_time / (c.control_substeps * self._dt)))
        settled = False
        for _ in range(n_max):
            if not self._step(c.control_substeps):
                return False, False
            if float(np.max(np.abs(self.sim.arm_qvel()))) < c.settle_velocity:
                settled = True
                break
        self._record()
        return True, settled

    def _actuate_gripper(self, open_cmd: int) -> tuple[bool, bool]:
        """Ramp the finger target; frames during actuation are not recorded (RLBench)."""
        c, sim = self.config, self.sim
        control_dt = c.control_substeps * self._dt
        start = float(sim.data.ctrl[sim.gripper_actuator])
        goal = FINGER_MAX if open_cmd else 0.0
        if c.magic_grasp and not open_cmd:
            self._magic_attach()
        if c.magic_grasp and open_cmd:
            self._magic_release()
        sim.gripper_open_cmd = int(open_cmd)
        ramp_steps = max(1, int(np.ceil(abs(goal - start) / c.gripper_speed / control_dt)))
        n_max = int(np.ceil(c.max_gripper_time / control_dt))
        for k in range(1, n_max + 1):
            u = min(1.0, k / ramp_steps)
            sim.data.ctrl[sim.gripper_actuator] = start + (goal - start) * u
            if not self._step(c.control_substeps):
                return False, False
            if u >= 1.0 and float(np.max(np.abs(sim.data.qvel[sim.finger_dof_adr]))) < 1e-3:
                return True, True
        return True, False

    # --- magic grasp (documented option, off by default) -------------------------------------
    def register_graspable_welds(self, welds: dict[str, int]) -> None:
        self._graspable_welds = dict(welds)

    def _magic_attach(self) -> None:
        # RLBench attaches every registered graspable its grasp sensor detects (any part inside the sensor).
        for body, eq in self._graspable_welds.items():
            if self.sim.overlaps(body, "panda/grasp_zone"):
                self._activate_weld(body, eq)

    def _activate_weld(self, body: str, eq: int) -> None:
        m, d = self.sim.model, self.sim.data
        hand = m.eq_obj1id[eq]
        obj = m.eq_obj2id[eq]
        # Relative pose of the object in the hand frame, so the weld holds it where it is.
        rel_pos = d.xmat[hand].reshape(3, 3).T @ (d.xpos[obj] - d.xpos[hand])
        rel_quat = np.empty(4)
        neg = np.empty(4)
        mujoco.mju_negQuat(neg, d.xquat[hand])
        mujoco.mju_mulQuat(rel_quat, neg, d.xquat[obj])
        m.eq_data[eq, 3:6] = rel_pos
        m.eq_data[eq, 6:10] = rel_quat
        m.eq_data[eq, 0:3] = 0.0
        d.eq_active[eq] = 1

    def _magic_release(self) -> None:
        for eq in self._graspable_welds.values():
            self.sim.data.eq_active[eq] = 0

    # --- state -------------------------------------------------------------------------------
    def _fk_positions(self, q_path: np.ndarray) -> np.ndarray:
        """TCP positions along a joint path (forward kinematics on the IK's scratch data)."""
        cfg = self.ik.configuration
        base = self.sim.data.qpos.copy()
        out = []
        for q in q_path:
            base[self.sim.arm_qpos_adr] = q
            cfg.update(base)
            out.append(cfg.data.site_xpos[self.sim.tcp_site].copy())
        return np.asarray(out)

    def _save_state(self):
        m, d = self.sim.model, self.sim.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, state, spec)
        return state, self.sim.gripper_open_cmd

    def _restore_state(self, saved) -> None:
        state, gripper = saved
        m, d = self.sim.model, self.sim.data
        mujoco.mj_setState(m, d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)
        self.sim.gripper_open_cmd = gripper
        self._blowup_warnings = self._instability_warnings()
