"""turn_tap (RLBench): turn the left or the right handle of a two-handle tap by more than 90 degrees.

RLBench's ``turn_tap.ttm`` is not public in readable form (``rlbench-tasks.md`` §1), so the tap is our own, in
task-base 'rel' coordinates: a chrome plinth (0.15 x 0.36 x 0.03 m) with a spout column set back at x = -0.09
and its arm reaching over the front, and two lever handles at (0, +-0.13) on vertical hinges (RLBench's
``left_joint`` / ``right_joint`` are ``tap_left_handle/joint`` at +y and ``tap_right_handle/joint`` at -y, left and
right as seen from the robot at base yaw 0). Each lever is a 9 x 2.2 x 2.4 cm bar on a thin stem, lying along the
base y axis at q = 0, with a red (left, hot) or blue (right, cold) cap. Small parts are boxes (a cylinder costs
~0.3 ms of software rendering per set of four camera frames, measured). The hinges turn +-150 degrees with
0.1 N m of friction, so a lever stays where it is left.

Success is RLBench's ``JointCondition(joint, 1.57)``: ``|q - q0| > 1.57`` rad on the chosen handle, either way.
The expert keeps RLBench's two waypoints: it moves to the lever with the fingers across it and closes them
(wp0, collision-aware), then turns the wrist by 105 degrees about the hinge axis (wp1, ``ignore_collisions``).
The closed pads hold the lever's flat sides, so the turn is carried by contact, not by friction. It turns
toward the side that brings the wrist back toward its home yaw. The hand is 20 cm wide along the finger axis
and sweeps a 10.4 cm circle while turning, so the spout stays >= 12.7 cm away from each hinge.

The placement box (x 0.10..0.30, y -0.15..0.15, RLBench's full yaw) keeps the tap inside the PerAct bounds
(x -0.11..0.51, |y| <= 0.36) and both handles reachable; with x down to 0.05, reaching a handle 0.2 m from the
robot's base made link 5 hit link 1 (measured). The evaluation-only ``turn_tap_new_position`` variant differs
only in that box (see its docstring).
"""

from __future__ import annotations

import numpy as np

from ...geometry import quat_to_matrix
from ..articulated import JointDynamics, hinged, joint_name, yaw_about_z
from ..props import attach_static, compound
from ..task import Keyframe, Task

HANDLE_Y = 0.13  # |rel y| of the two hinges
HINGE_Z = 0.05  # hinge frame (top of the escutcheons) above the table
LEVER_Z = 0.042  # lever centre above the hinge frame; the TCP grasps it there
TURN = np.deg2rad(105.0)  # commanded wrist turn (success needs > 90 deg)
SUCCESS_ANGLE = 1.57  # RLBench JointCondition threshold (rad)
HANDLE_DYNAMICS = JointDynamics(frictionloss=0.1, damping=0.02, armature=0.002, range=(-2.6, 2.6))
_CHROME = (0.72, 0.74, 0.78)
_DARK_CHROME = (0.5, 0.52, 0.56)
HANDLES = (("left", +1.0, (0.85, 0.12, 0.1)), ("right", -1.0, (0.1, 0.25, 0.85)))  # name, side, cap colour


def tap_body():
    parts = [
        dict(type="box", size=(0.075, 0.18, 0.015), pos=(-0.035, 0, 0.015), rgba=_DARK_CHROME),  # plinth
        dict(type="cylinder", size=(0.016, 0.095), pos=(-0.09, 0, 0.125), rgba=_CHROME),  # spout column
        dict(type="box", size=(0.07, 0.014, 0.012), pos=(-0.02, 0, 0.21), rgba=_CHROME),  # spout arm
        dict(type="cylinder", size=(0.012, 0.02), pos=(0.05, 0, 0.19), rgba=_CHROME),  # nozzle
    ]
    for side in (1, -1):  # escutcheons under the handles
        parts.append(dict(type="box", size=(0.018, 0.018, 0.01), pos=(0, side * HANDLE_Y, 0.04), rgba=_CHROME))
    return compound("tap", parts, semantic="tap")


def tap_handle(name: str, cap_rgb):
    parts = [
        dict(type="box", size=(0.007, 0.007, 0.015), pos=(0, 0, 0.015), rgba=_CHROME, mass=0.02),  # stem
        dict(type="box", size=(0.011, 0.045, 0.012), pos=(0, 0, LEVER_Z), rgba=_CHROME, mass=0.05),  # lever
        dict(type="box", size=(0.008, 0.008, 0.003), pos=(0, 0, LEVER_Z + 0.015), rgba=cap_rgb, mass=0.005),
    ]
    return hinged(name, parts, HANDLE_DYNAMICS, axis=(0, 0, 1), joint="joint")


class TurnTap(Task):
    name = "turn_tap"
    num_variations = 2
    variation_names = ("left", "right")
    templates = ("turn %s tap", "rotate the %s tap", "grasp the %s tap and turn it")
    base_yaw_range = (-np.pi, np.pi)
    base_xy_range = ((0.10, 0.30), (-0.15, 0.15))

    def build(self, arena, base) -> None:
        attach_static(base, tap_body())
        for name, side, cap in HANDLES:
            attach_static(base, tap_handle(f"tap_{name}_handle", cap), pos=(0, side * HANDLE_Y, HINGE_Z))

    def static_obstacles(self) -> tuple[str, ...]:
        return ("tap/",)

    def handle_joint(self, variation: int | None = None) -> str:
        v = self.variation if variation is None else variation
        return joint_name(f"tap_{HANDLES[v][0]}_handle", "joint")

    def init_episode(self, sim, variation, rng) -> None:
        for name, _, _ in HANDLES:  # RLBench starts both handles at their model pose
            sim.set_joint_qpos(joint_name(f"tap_{name}_handle", "joint"), 0.0)

    def success(self, sim) -> bool:
        return bool(sim.joint_turned(self.handle_joint(), SUCCESS_ANGLE))

    def expert_keyframes(self, sim) -> list[Keyframe]:
        side = HANDLES[self.variation][1]
        pos, _ = self.to_world(sim, (0.0, side * HANDLE_Y, HINGE_Z + LEVER_Z))
        _, base_quat = sim.body_pose(self.BASE)
        base_yaw = 2.0 * np.arctan2(base_quat[3], base_quat[0])
        # Tool x along the lever (base y at q = 0, turned by the current q) puts the fingers across it.
        lever_yaw = base_yaw + np.pi / 2 + sim.joint_qpos(self.handle_joint())
        grasp = self.grasp_quat_topdown(lever_yaw)
        tool_x = quat_to_matrix(grasp)[:, 0]
        # Turn back toward the home wrist yaw (tool x forward), keeping joint 7 well inside its range.
        turn = -TURN if tool_x[1] > 0 else TURN
        return [
            Keyframe(pos, grasp, gripper_open=0, ignore_collisions=0),
            Keyframe(pos, yaw_about_z(grasp, turn), gripper_open=0, ignore_collisions=1),
        ]


class TurnTapNewPosition(TurnTap):
    """Evaluation-only generalization variant of ``turn_tap`` (GNFactor/DNAct "new position", N).

    Identical tap, variations, instructions, success and expert; only the spawn box of the task base differs:
    x in [0.10, 0.30] as in training but y in [0.21, 0.29] (to the robot's left), disjoint from the training box
    (y in [-0.15, 0.15]) by 6 cm. The yaw range stays the full circle; the tap stays inside the PerAct bounds
    (y up to 0.50). Never used for training.
    """

    name = "turn_tap_new_position"
    eval_only = True
    base_xy_range = ((0.10, 0.30), (0.21, 0.29))


TASKS = (TurnTap, TurnTapNewPosition)
