"""Where an episode stands on the scripted expert's plan: the reference states of the plan and the on-plan test.

The expert's plan of a scene (``env.expert_plan``, keyframes ``k_0 .. k_{K-1}``) is computed at reset from the scene
alone, so the same seed always gives the same plan. :func:`reference_states` executes it once and records the world
after every keyframe: ``ref[0]`` is the initial state, ``ref[i + 1]`` the state after ``k_i``. A state of the world is
what the rest of the plan depends on (:class:`WorldState`): every non-robot degree of freedom (free objects' poses,
hinges and slides), the commanded gripper state and the gripper (TCP) pose.

**On plan** (what DAgger rows and DART noise use, ``docs/design.md`` section 4): a state is on the plan at progress
``i`` when it matches ``ref[i]`` within :class:`PlanTolerance`: every object where the plan has it (positions within
``object_m``, orientations within ``object_deg``, joint coordinates within ``joint``), the same gripper command, and
the TCP within ``tcp_m`` / ``tcp_deg`` of the plan's pose. The expert's label of such a state is the plan's next
keyframe ``k_i``: from a TCP a few centimetres off the plan's pose, with the world as the plan has it, the plan's next
keyframe is where the expert goes (the keyframes are absolute goals, not offsets).

**A missed free keyframe** (:func:`advance`): ``k_i`` is *free* when on the plan it moves no object and leaves the hand
touching no movable prop (an approach pose, closing the fingers in the air, a retreat). If a policy was to execute
``k_i`` and the world is still as the plan has it (no object moved, the hand touches nothing, the gripper command is
``ref[i]``'s or ``ref[i + 1]``'s) but the TCP ended beyond ``tcp_m`` (within ``recover_m``) of the plan's pose, the
expert's label is ``k_i`` again: it goes back to the pose it should have reached (at most ``max_repeats`` times per
keyframe). Every other state (an object pushed or dropped elsewhere, a grasp that missed, the gripper far off) is
*off plan*: our experts compute their plans from the initial scene only, so they cannot relabel it, and such states
are not stored.

A keyframe is *perturbable* (DART may execute a noisy version of it, :func:`perturbable`) when on the plan it neither
opens nor closes the gripper, turns or slides no articulated part, and every object either stays where it is or is
carried rigidly by the gripper: approach poses, retreats and transports of a grasped object. From a noisy version of
such a keyframe the plan's next keyframe brings the episode back to the plan; noise on a grasp, a release, a push or
a door pull would change the world in a way the plan cannot undo.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..geometry import quat_angle_deg, quat_multiply, quat_to_matrix
from ..sim.scene import ROBOT_PREFIX


@dataclass(frozen=True)
class PlanTolerance:
    """How far a state may be from the plan's and still count as on plan (defaults: measured deviations of the
    executed keyframes are 0.7-2 cm, and the policy's next prediction 2-8 cm, ``docs/design.md`` section 9)."""

    tcp_m: float = 0.04  # gripper position within this of the plan's pose (DAgger's and diagnose's one default)
    tcp_deg: float = 20.0  # gripper orientation
    object_m: float = 0.015  # free objects' positions
    object_deg: float = 15.0  # free objects' orientations
    joint: float = 0.05  # hinge (rad) and slide (m) coordinates of articulated props
    recover_m: float = 0.15  # a missed free keyframe is relabelled when the TCP is within this of the plan's pose
    max_repeats: int = 2  # and at most this many times per keyframe

    def __post_init__(self):
        for name in ("tcp_m", "tcp_deg", "object_m", "object_deg", "joint", "recover_m"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"plan tolerance {name} must be > 0, got {value!r}")
        if self.max_repeats < 0:
            raise ValueError(f"plan tolerance max_repeats must be >= 0, got {self.max_repeats!r}")


@dataclass
class WorldState:
    free_pos: np.ndarray  # [F, 3] free-joint bodies' positions
    free_quat: np.ndarray  # [F, 4] their orientations (wxyz)
    joints: np.ndarray  # [J] hinge / slide coordinates of the props
    gripper_open: int  # the commanded gripper state
    tcp_pos: np.ndarray  # [3]
    tcp_quat: np.ndarray  # [4]
    touching: bool = False  # the robot is in contact with a movable prop


def _prop_joints(model: mujoco.MjModel) -> tuple[list[int], list[int]]:
    """qpos addresses of the props' free joints and of their scalar (hinge / slide) joints."""
    free, scalar = [], []
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or ""
        if name.startswith(ROBOT_PREFIX):
            continue
        kind = int(model.jnt_type[j])
        if kind == mujoco.mjtJoint.mjJNT_FREE:
            free.append(int(model.jnt_qposadr[j]))
        elif kind in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            scalar.append(int(model.jnt_qposadr[j]))
    return free, scalar


def _movable_geoms(model: mujoco.MjModel) -> set[int]:
    """Geoms of the props that can move: bodies with a (non-robot) joint of their own or above them."""
    moving = set()
    for b in range(model.nbody):
        a = b
        while a > 0:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, a) or ""
            if not name.startswith(ROBOT_PREFIX) and model.body_jntnum[a] > 0:
                moving.add(b)
                break
            a = int(model.body_parentid[a])
    return {g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in moving}


def world_state(env) -> WorldState:
    """The state of ``env`` (a ``PandaKeyframeEnv``) that the rest of the expert's plan depends on."""
    sim = env.sim
    free, scalar = _prop_joints(sim.model)
    qpos = sim.data.qpos
    pos, quat = sim.tcp_pose()
    if getattr(sim, "_plan_movable_geoms", None) is None:  # the scene's structure never changes: once per sim
        sim._plan_movable_geoms = _movable_geoms(sim.model)
    return WorldState(
        free_pos=np.array([qpos[a:a + 3] for a in free]).reshape(-1, 3),
        free_quat=np.array([qpos[a + 3:a + 7] for a in free]).reshape(-1, 4),
        joints=np.array([qpos[a] for a in scalar], dtype=np.float64),
        gripper_open=int(sim.gripper_open_cmd), tcp_pos=np.asarray(pos, dtype=np.float64).copy(),
        tcp_quat=np.asarray(quat, dtype=np.float64).copy(),
        touching=sim.in_contact(sim.robot_geoms, sim._plan_movable_geoms))


def same_objects(a: WorldState, b: WorldState, tol: PlanTolerance) -> bool:
    """Every prop where the other state has it, and the same gripper command."""
    if a.gripper_open != b.gripper_open:
        return False
    if len(a.free_pos) and np.linalg.norm(a.free_pos - b.free_pos, axis=-1).max() > tol.object_m:
        return False
    if len(a.free_quat) and float(np.max(quat_angle_deg(a.free_quat, b.free_quat))) > tol.object_deg:
        return False
    return not (len(a.joints) and np.abs(a.joints - b.joints).max() > tol.joint)


def on_plan(state: WorldState, ref: WorldState, tol: PlanTolerance) -> bool:
    """``state`` matches the plan's ``ref``: the same objects and gripper command, the TCP near the plan's pose."""
    if not same_objects(state, ref, tol):
        return False
    if np.linalg.norm(state.tcp_pos - ref.tcp_pos) > tol.tcp_m:
        return False
    return float(quat_angle_deg(state.tcp_quat, ref.tcp_quat)) <= tol.tcp_deg


def reference_states(env, seed: int, variation_offset: int = 0) -> list[WorldState]:
    """Reset ``env`` to the scene of ``seed`` (``variation_offset``: ``Env.reset_scene``'s), execute the expert's plan,
    return ``[ref_0, .., ref_K]``; ``env`` is left at the end of the plan (reset it again before using the scene)."""
    env.reset_scene(seed, variation_offset=variation_offset)
    refs = [world_state(env)]
    for kf in env.expert_plan:
        env.executor.execute(kf)
        refs.append(world_state(env))
    return refs


def progress(state: WorldState, refs: list[WorldState], start: int, tol: PlanTolerance) -> int | None:
    """The plan progress of ``state``: the largest ``i >= start`` whose reference it matches, trying ``start + 1``
    then ``start`` (one keyframe forward, or none); None when it is off plan."""
    for i in (start + 1, start):
        if i < len(refs) and on_plan(state, refs[i], tol):
            return i
    return None


def free_keyframe(refs: list[WorldState], i: int, tol: PlanTolerance) -> bool:
    """Keyframe ``k_i`` moves no object on the plan and leaves the hand touching no movable prop."""
    a, b = refs[i], refs[i + 1]
    same = WorldState(b.free_pos, b.free_quat, b.joints, a.gripper_open, b.tcp_pos, b.tcp_quat)
    return same_objects(a, same, tol) and not b.touching


def advance(state: WorldState, refs: list[WorldState], i: int, repeats: int, tol: PlanTolerance) -> int | None:
    """The progress after a policy executed its action from progress ``i`` (labelled ``k_i``): ``i + 1`` or ``i`` when
    the state is on the plan there; ``i`` again when ``k_i`` is a free keyframe the policy missed (the world as the
    plan has it, the TCP beyond ``tcp_m`` but within ``recover_m`` of the plan's pose; fewer than ``max_repeats``
    ``repeats`` of it so far); None when it is off plan."""
    p = progress(state, refs, i, tol)
    if p is not None or i + 1 >= len(refs) or repeats >= tol.max_repeats:
        return p
    target = refs[i + 1]
    if not free_keyframe(refs, i, tol) or state.touching:
        return None
    if state.gripper_open not in (refs[i].gripper_open, target.gripper_open):
        return None
    as_before = WorldState(state.free_pos, state.free_quat, state.joints, refs[i].gripper_open, state.tcp_pos,
                           state.tcp_quat)
    if not same_objects(as_before, refs[i], tol):
        return None
    return i if np.linalg.norm(state.tcp_pos - target.tcp_pos) <= tol.recover_m else None


def _in_tcp_frame(state: WorldState) -> tuple[np.ndarray, np.ndarray]:
    """The free objects' positions and orientations in the gripper's frame."""
    R = quat_to_matrix(state.tcp_quat)
    pos = (state.free_pos - state.tcp_pos) @ R
    conj = state.tcp_quat * np.array([1.0, -1.0, -1.0, -1.0])
    return pos, quat_multiply(np.broadcast_to(conj, state.free_quat.shape), state.free_quat)


def perturbable(refs: list[WorldState], tol: PlanTolerance) -> list[bool]:
    """Per plan keyframe: may DART perturb it (see the module docstring)? Its gripper command is the one before it,
    no articulated part moves, and every free object stays or keeps its pose in the gripper's frame."""
    out = []
    for a, b in zip(refs[:-1], refs[1:], strict=True):
        ok = a.gripper_open == b.gripper_open and not (len(a.joints) and np.abs(a.joints - b.joints).max() > tol.joint)
        if ok and len(a.free_pos):
            moved = (np.linalg.norm(a.free_pos - b.free_pos, axis=-1) > tol.object_m) | \
                    (quat_angle_deg(a.free_quat, b.free_quat) > tol.object_deg)
            (pa, qa), (pb, qb) = _in_tcp_frame(a), _in_tcp_frame(b)
            carried = (np.linalg.norm(pa - pb, axis=-1) <= tol.object_m) & (quat_angle_deg(qa, qb) <= tol.object_deg)
            ok = bool(np.all(~moved | carried))
        out.append(ok)
    return out
