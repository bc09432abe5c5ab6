"""open_fridge (RLBench): grip the top door's handle and swing the door open.

Sizes and poses from ``rlbench-tasks.md`` §3 (task-base 'rel' coordinates), rounded: the fridge body spans
x 0.31..0.55, y +-0.173, z 0..0.956 and faces -x (the robot); two doors (0.029 m slabs, 0.344 m wide) hinge on
vertical axes at its front -y edge, rel (0.31, -0.173): the bottom door covers z 0.02..0.38, the top door
z 0.395..0.945. The top door's handle is a vertical bar (1.5 cm diameter, z 0.44..0.86) on two mounts, its axis
3.5 cm in front of the door at y = 0.14 (RLBench grasps it at rel (0.274, 0.146, 0.545)). The top hinge resists
with 0.1 N m of friction (RLBench: a locked motor with 0.052 N m maximum torque), the bottom one with 2.64 N m
(RLBench's value), so doors stay where they are left. Doors open 0..90 degrees.

Success is RLBench's ``JointCondition(top_joint, 70 deg)`` from the episode's start angle (0).

Expert: RLBench wp0 (pre-grasp 6.5 cm in front of the handle, collision-aware) and wp1 (close on the handle,
``ignore_collisions``), then RLBench's curved wp2 path as three straight chords of the handle's circle
(26, 52, 78 deg), 5 keyframes instead of 3. Our keyframes are straight moves, and a chord's sagitta (1 cm for
26 deg) is about what the pinched bar tolerates: it is held rigidly along the closing axis, which is radial.
For reach (measured), the grasp is pitched 30 deg down about the closing axis and the wrist turns by half the
door angle only; the door turns about the round bar inside the pinch, and the hand stays clear of the door.

Placement: RLBench's yaw range (+-45 deg). Turned about the base origin, 0.3 m in front of the fridge, it swings
the fridge by +-0.3 m, and no spawn box of the base keeps the fridge inside the PerAct bounds. So, like RLBench's
``SpawnBoundary`` (which fits the rotated task into the workspace), ``sample_base_pose`` draws the yaw, then the
fridge's centre until its footprint lies inside the PerAct bounds in xy, clear of the arm's home pose, with every
handle waypoint 5 cm inside the bounds. Its top (z = 1.71) stands above the bounds (1.6), as in RLBench.
"""

from __future__ import annotations

import numpy as np

from ...geometry import SCENE_BOUNDS, matrix_to_quat
from ..arena import TABLE_HEIGHT
from ..articulated import JointDynamics, arc_points, hinged, joint_name, yaw_about_z
from ..props import attach_static, compound
from ..scene import Sim
from ..task import Keyframe, Task

HINGE_XY = (0.31, -0.173)
HANDLE_XY = (0.246, 0.14)  # handle bar axis
GRASP_Z = 0.545  # RLBench wp1 height
PRE_GRASP_BACK = 0.065  # RLBench wp0 is 6.5 cm in front of wp1
DOOR_WIDTH, DOOR_THICK, HINGE_GAP = 0.344, 0.029, 0.001  # the slab clears the body's front by 1 mm
OPEN_ANGLES = np.deg2rad([26.0, 52.0, 78.0])  # chord ends of the swing (success needs > 70 deg)
SUCCESS_ANGLE = np.deg2rad(70.0)
# The wrist turns by half the door angle: the pinch on the round bar lets the door turn inside the fingers, and a
# wrist turned with the door by the full 78 deg was out of reach for most bases with yaw > +20 deg (measured).
WRIST_FOLLOW = 0.5
TOP_DOOR = JointDynamics(frictionloss=0.1, damping=0.1, armature=0.01, range=(0.0, np.pi / 2))
BOTTOM_DOOR = JointDynamics(frictionloss=2.64, damping=0.5, armature=0.01, range=(0.0, np.pi / 2))
BODY_XY = ((0.28, 0.55), (-0.173, 0.173))  # footprint with the closed doors (rel)
# The robot's arm at its home pose (measured: links 5-7, hand and fingers reach x = 0.312, y -0.10..0.15) plus 2 cm;
# the fridge is taller than the arm's home height, so its footprint must stay out of this box.
HOME_ARM_XY = ((-0.30, 0.335), (-0.125, 0.175))
MAX_PLACEMENT_DRAWS = 1000
_WHITE = (0.9, 0.91, 0.92)
_INNER = (0.78, 0.8, 0.82)
_STEEL = (0.55, 0.57, 0.6)
# Fingers across the bar (tool y along base y), tool z into the door pitched 30 deg down, tool x up and forward.
# RLBench's wp0/wp1 point level (rpy (-148.8, 90, -148.8)); a level grasp 0.545 m above the table, 0.3-0.45 m in
# front of the robot, needs joint 6 at its upper limit or joint 5 at its limit (measured), and IK then wandered
# off the straight chords. Pitching about the closing axis keeps the pads vertical on the vertical bar.
GRASP_PITCH = np.deg2rad(30.0)
GRASP_ROT = matrix_to_quat(np.array([[np.sin(GRASP_PITCH), 0.0, np.cos(GRASP_PITCH)], [0.0, -1.0, 0.0],
                                     [np.cos(GRASP_PITCH), 0.0, -np.sin(GRASP_PITCH)]]))


def fridge_body():
    x0, x1, hy, top = 0.31, 0.55, 0.173, 0.956
    cx, hx = (x0 + x1) / 2, (x1 - x0) / 2
    parts = [
        dict(type="box", size=(0.01, hy, top / 2), pos=(x1 - 0.01, 0, top / 2), rgba=_WHITE),  # back
        dict(type="box", size=(hx, 0.01, top / 2), pos=(cx, hy - 0.01, top / 2), rgba=_WHITE),  # sides
        dict(type="box", size=(hx, 0.01, top / 2), pos=(cx, -hy + 0.01, top / 2), rgba=_WHITE),
        dict(type="box", size=(hx, hy, 0.01), pos=(cx, 0, top - 0.01), rgba=_WHITE),  # top
        dict(type="box", size=(hx, hy, 0.01), pos=(cx, 0, 0.01), rgba=_WHITE),  # bottom
        dict(type="box", size=(hx, hy, 0.01), pos=(cx, 0, 0.39), rgba=_INNER),  # divider
    ]
    for z in (0.6, 0.78):  # shelves of the top compartment
        parts.append(dict(type="box", size=(hx - 0.02, hy - 0.02, 0.005), pos=(cx + 0.01, 0, z), rgba=_INNER))
    return compound("fridge", parts, semantic="fridge")


def fridge_door(name: str, z0: float, z1: float, dynamics: JointDynamics, handle_z: tuple[float, float]):
    """A door slab in the hinge frame (hinge at its back -y edge) with a vertical bar handle at its +y side."""
    hx, hy = HANDLE_XY[0] - HINGE_XY[0], HANDLE_XY[1] - HINGE_XY[1]
    face = -DOOR_THICK - HINGE_GAP  # x of the door's front face in the hinge frame
    h0, h1 = handle_z
    parts = [
        dict(type="box", size=(DOOR_THICK / 2, DOOR_WIDTH / 2, (z1 - z0) / 2),
             pos=(face + DOOR_THICK / 2, DOOR_WIDTH / 2 + HINGE_GAP, (z0 + z1) / 2), rgba=_WHITE, mass=1.0),
        dict(type="cylinder", size=(0.0075, (h1 - h0) / 2), pos=(hx, hy, (h0 + h1) / 2), rgba=_STEEL, mass=0.1),
    ]
    for z in (h0 + 0.01, h1 - 0.01):  # the bar's two mounts, from its axis to the door's face
        parts.append(dict(type="box", size=((face - hx) / 2, 0.007, 0.01), pos=((hx + face) / 2, hy, z),
                          rgba=_STEEL, mass=0.02))
    return hinged(name, parts, dynamics, axis=(0, 0, 1), joint="joint")


def _overlaps_home_arm(base_xy: np.ndarray, rot: np.ndarray) -> bool:
    """Whether the fridge footprint (base pose ``base_xy``, ``rot``) overlaps the arm's home-pose box in xy."""
    (bx0, bx1), (by0, by1) = BODY_XY
    (hx0, hx1), (hy0, hy1) = HOME_ARM_XY
    r3 = np.eye(3)
    r3[:2, :2] = rot
    body = (np.array([*(base_xy + rot @ [(bx0 + bx1) / 2, (by0 + by1) / 2]), 0.0]), r3,
            np.array([(bx1 - bx0) / 2, (by1 - by0) / 2, 1.0]))
    arm = (np.array([(hx0 + hx1) / 2, (hy0 + hy1) / 2, 0.0]), np.eye(3),
           np.array([(hx1 - hx0) / 2, (hy1 - hy0) / 2, 1.0]))
    return Sim.obb_overlap(body, arm)


class OpenFridge(Task):
    name = "open_fridge"
    num_variations = 1
    templates = ("open fridge", "grip the handle and slide the fridge door open", "open the fridge door")
    base_yaw_range = (-np.pi / 4, np.pi / 4)
    # the cabinet's and the top door's upper edges, above the front view's top edge (about 1.5 m there) as in RLBench
    out_of_view_ok = ("fridge/fridge_2", "fridge/fridge_3", "fridge/fridge_7", "fridge_top_door/fridge_top_door_3")
    #: for this task, the spawn box of the fridge footprint's centre (see sample_base_pose)
    base_xy_range = ((0.30, 0.60), (-0.35, 0.35))
    TOP_JOINT = joint_name("fridge_top_door", "joint")
    BOTTOM_JOINT = joint_name("fridge_bottom_door", "joint")

    def build(self, arena, base) -> None:
        attach_static(base, fridge_body())
        hinge = (*HINGE_XY, 0.0)
        attach_static(base, fridge_door("fridge_top_door", 0.395, 0.945, TOP_DOOR, (0.44, 0.86)), pos=hinge)
        attach_static(base, fridge_door("fridge_bottom_door", 0.02, 0.38, BOTTOM_DOOR, (0.26, 0.36)), pos=hinge)

    def sample_base_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """RLBench's ``SpawnBoundary``: a uniform yaw, then a uniform position among those where the fridge fits.

        The yaw is drawn once; the fridge's footprint centre is redrawn in ``base_xy_range`` until the footprint
        lies inside the PerAct bounds and clear of the arm's home pose and every handle waypoint lies inside the
        bounds (the last draw is kept if none fits). The IK feasibility test of the env comes on top.
        """
        yaw = float(rng.uniform(*self.base_yaw_range))
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s], [s, c]])
        (bx0, bx1), (by0, by1) = BODY_XY
        corners = np.array([[x, y] for x in (bx0, bx1) for y in (by0, by1)])
        centre = corners.mean(axis=0)
        handle = arc_points(HINGE_XY, HANDLE_XY, np.concatenate([[0.0], OPEN_ANGLES]))
        (x0, x1), (y0, y1) = self.base_xy_range
        lo, hi = np.asarray(SCENE_BOUNDS[:2]), np.asarray(SCENE_BOUNDS[3:5])
        for _ in range(MAX_PLACEMENT_DRAWS):
            base = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)]) - rot @ centre
            body = corners @ rot.T + base
            path = handle @ rot.T + base
            if (np.all(body >= lo) and np.all(body <= hi) and np.all(path >= lo + 0.05) and np.all(path <= hi - 0.05)
                    and not _overlaps_home_arm(base, rot)):
                break
        return np.array([base[0], base[1], TABLE_HEIGHT]), yaw

    def static_obstacles(self) -> tuple[str, ...]:
        # The doors too: the straight descent from the home pose to wp0 otherwise swept the arm into the top door.
        return ("fridge/", "fridge_top_door/", "fridge_bottom_door/")

    def init_episode(self, sim, variation, rng) -> None:
        sim.set_joint_qpos(self.TOP_JOINT, 0.0)
        sim.set_joint_qpos(self.BOTTOM_JOINT, 0.0)

    def success(self, sim) -> bool:
        return bool(sim.joint_turned(self.TOP_JOINT, SUCCESS_ANGLE))

    def _pose(self, sim, xy, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        return self.to_world(sim, (xy[0], xy[1], GRASP_Z), quat_rel=yaw_about_z(GRASP_ROT, yaw))

    def expert_keyframes(self, sim) -> list[Keyframe]:
        q0 = sim.joint_qpos(self.TOP_JOINT)
        handle = arc_points(HINGE_XY, HANDLE_XY, [q0])[0]
        pre = handle - PRE_GRASP_BACK * np.array([np.cos(q0), np.sin(q0)])
        kfs = [Keyframe(*self._pose(sim, pre, q0), gripper_open=1, ignore_collisions=0),
               Keyframe(*self._pose(sim, handle, q0), gripper_open=0, ignore_collisions=1)]
        # Chord ends on the handle's circle (pushing them outward by half the sagitta made the bar slip, measured).
        for a, xy in zip(OPEN_ANGLES, arc_points(HINGE_XY, HANDLE_XY, OPEN_ANGLES), strict=True):
            kfs.append(Keyframe(*self._pose(sim, xy, q0 + WRIST_FOLLOW * (a - q0)), gripper_open=0,
                                ignore_collisions=1))
        return kfs


TASKS = (OpenFridge,)
