"""put_money_in_safe (RLBench): take the stack of bank notes from the top of the safe and put it on a shelf.

Sizes and poses from ``rlbench-tasks.md`` §10 (task-base 'rel' coordinates): the safe (0.236 deep x 0.31 wide x
0.495 m tall) stands at rel (-0.048, -0.250) turned -69.9 deg, its open front facing the base origin; the door
hangs open (120 deg, static; RLBench's is open and never moves) off the front corner at RLBench's ``safe_joint``
(rel (0.057, -0.086) here, (0.047, -0.090) there). Shelf surfaces at 0.014 (the floor), 0.159 and 0.314 m carry
RLBench's detectors (0.20 x 0.20 x 0.01 boxes, centres at z 0.019 / 0.164 / 0.319). The stack of notes (0.125 x
0.053 x 0.032 m, 0.5 kg, RLBench's mass) is resampled each episode on the safe's top inside RLBench's 0.223 x
0.283 boundary, yaw in [0, pi/2] relative to the safe. Success: nothing grasped and the stack overlaps the named
shelf's detector.

Expert (5 keyframes, RLBench's count): every pose points down and leans TILT about the finger axis (RLBench's
rpy (-178.6, 48.3, 112.5) leans 48 deg), the fingers across the stack's width at its centre: pre-grasp 6 cm back
along the tool axis; grasp; carry out (straight, up and out in front of the safe, the wrist turning the stack's
long axis into the insertion direction); in front of the shelf; insert 12.7 cm and release, the stack's centre
3.5 cm past the shelf's edge. Deviations, all measured: a 55 deg lean (at 48 deg the wrist, link 7, hit the
front edge of the shelf above the bottom one); the TCP 3.7 cm above the shelf when inserting (RLBench's
``dummy_shelf`` targets are 2.7 cm above it; there the stack, sagging a few mm in the grasp, caught on the
shelf's edge); the insertion direction may turn up to 25 deg off the safe's axis (see ``expert_keyframes``).

Placement: yaw in [0, pi/2] (RLBench); the scene centre is drawn uniformly in ``base_xy_range`` and redrawn
while the safe or its door leave the PerAct bounds or come near the robot's base, or the safe's front and top
leave the Panda's reach (RLBench rejects placements whose waypoints fail).
"""

from __future__ import annotations

import numpy as np

from ...geometry import quat_multiply, quat_to_matrix
from ..arena import ROBOT_BASE_POS
from ..placement import centered_base_pose, tool_quat, within_reach, within_scene_bounds, world_xy
from ..props import add_sensor, attach_free, attach_static, compound, yaw_quat
from ..task import Keyframe, Task

SAFE_REL = (-0.048, -0.250)
SAFE_YAW = np.radians(-69.9)
SAFE_HALF = (0.118, 0.155, 0.2475)  # local: x depth (front at -x), y width, z height
WALL = 0.005
SHELF_TOPS = (0.014, 0.159, 0.314)
# TCP height when inserting: 3.7 cm above the shelf, the stack 1.2 cm above it (RLBench's dummy_shelf{0,1,2} are
# 2.7 cm above it, at 0.041 / 0.186 / 0.341; there the held stack, sagging a few mm in the grasp, caught on the
# shelf's front edge, measured)
TARGET_Z = tuple(top + 0.037 for top in SHELF_TOPS)
DOOR_OPEN = np.radians(120.0)
STACK_HALF = (0.0625, 0.0265, 0.016)
BOUNDARY_HALF = (0.1115, 0.1415)  # RLBench dollar_stack_boundary on the safe's top
TILT = np.radians(55.0)
# TCP above the stack's bottom: the leaning fingertips stay 1.1 cm above what it lies on, beyond the planner's 1 cm
# collision margin (nearer, the collision-aware descent stopped short of the grasp, measured)
GRASP_DZ = 0.025
FRONT_X = -0.21  # local x of the TCP in front of a shelf (the stack's front end 3 cm before the safe)
INSERT_X = -0.083  # local x of the TCP when releasing: the stack's centre 3.5 cm past the shelf's edge
OUT_DZ = 0.13  # TCP above the safe's top when carried out in front of it
LEAD_OFF = np.radians(40.0)  # insertion direction off the line from the robot's base (see expert_keyframes)
LEAD_MAX = np.radians(25.0)  # ... and at most this far off the safe's axis: the hand (20 cm wide) clears the walls
SCENE_CENTER = (-0.09, -0.17)  # between the safe and its front approach
# Horizontal distance (m) from the robot's base of the points in front of / inside the safe (nearer, the arm
# folded onto joint 2's limit and dropped the stack at the bottom shelf, measured) and of the safe's corners.
FRONT_REACH = (0.40, 0.75)
TOP_REACH = (0.25, 0.80)
DOOR_CLEARANCE = 0.30  # the door's free edge from the robot's base (its base link is ~0.11 m in radius)
_STEEL = (0.32, 0.34, 0.37)


def safe_to_rel(p) -> np.ndarray:
    """A point in the safe's frame (origin at its bottom centre, front at -x) in the task-base frame."""
    c, s = np.cos(SAFE_YAW), np.sin(SAFE_YAW)
    return np.array([SAFE_REL[0] + c * p[0] - s * p[1], SAFE_REL[1] + s * p[0] + c * p[1], p[2]])


def safe_body():
    hx, hy, hz = SAFE_HALF
    parts = [
        dict(type="box", size=(hx, hy, SHELF_TOPS[0] / 2), pos=(0, 0, SHELF_TOPS[0] / 2), rgba=_STEEL),
        dict(type="box", size=(hx, hy, WALL), pos=(0, 0, 2 * hz - WALL), rgba=_STEEL),
        dict(type="box", size=(WALL, hy, hz), pos=(hx - WALL, 0, hz), rgba=_STEEL),
        dict(type="box", size=(hx, WALL, hz), pos=(0, hy - WALL, hz), rgba=_STEEL),
        dict(type="box", size=(hx, WALL, hz), pos=(0, -hy + WALL, hz), rgba=_STEEL),
    ]
    for top in SHELF_TOPS[1:]:
        parts.append(dict(type="box", size=(hx - WALL, hy - 2 * WALL, WALL), pos=(-WALL, 0, top - WALL),
                          rgba=(0.45, 0.47, 0.5)))
    return compound("safe_body", parts, semantic="safe body")


def _door_point(u: float, v: float) -> np.ndarray:
    """Safe-frame xy of a point of the open door (u: along the closed door's outward normal, v: from the hinge
    at the front +y corner along the closed door)."""
    c, s = np.cos(-DOOR_OPEN), np.sin(-DOOR_OPEN)
    return np.array([-SAFE_HALF[0] + c * u - s * v, SAFE_HALF[1] + s * u + c * v])


def safe_door():
    """The open door in the safe's frame: hinged at the front +y corner, swung out by DOOR_OPEN."""
    _, hy, hz = SAFE_HALF
    dial_q = quat_multiply(yaw_quat(-DOOR_OPEN), np.array([np.sqrt(0.5), 0, np.sqrt(0.5), 0]))  # axis: door normal
    parts = [dict(type="box", size=(0.01, hy, hz), pos=(*_door_point(-0.01, -hy), hz), quat=tuple(yaw_quat(-DOOR_OPEN)),
                  rgba=(0.28, 0.30, 0.33)),
             dict(type="cylinder", size=(0.03, 0.006), pos=(*_door_point(-0.026, -hy), hz + 0.05), quat=tuple(dial_q),
                  rgba=(0.75, 0.7, 0.4))]  # the combination dial on the door's outside
    return compound("safe_door", parts, semantic="safe door")


def dollar_stack():
    parts = [dict(type="box", size=STACK_HALF, rgba=(0.55, 0.7, 0.5), mass=0.49),
             dict(type="box", size=(0.012, STACK_HALF[1] + 0.0005, STACK_HALF[2] + 0.0005), rgba=(0.9, 0.85, 0.7),
                  contype=0, conaffinity=0, mass=0.01)]  # paper band
    return compound("dollar_stack", parts, semantic="dollar stack")


class PutMoneyInSafe(Task):
    name = "put_money_in_safe"
    num_variations = 3
    variation_names = ("bottom", "middle", "top")
    templates = (
        "put the money away in the safe on the %s shelf",
        "leave the money on the %s shelf on the safe",
        "place the stack of bank notes on the %s shelf of the safe",
    )
    base_yaw_range = (0.0, np.pi / 2)
    #: spawn box of the scene centre SCENE_CENTER (not of the base origin), world xy; see sample_base_pose
    base_xy_range = ((0.0, 0.45), (-0.3, 0.3))
    graspables = ("dollar_stack",)

    def build(self, arena, base) -> None:
        mount = dict(pos=(*SAFE_REL, 0.0), quat=tuple(yaw_quat(SAFE_YAW)))
        attach_static(base, safe_body(), **mount)
        attach_static(base, safe_door(), **mount)
        attach_free(arena, dollar_stack(), pos=(0, 0, -1))
        for i, top in enumerate(SHELF_TOPS):
            add_sensor(base, f"success_detector{i}", pos=safe_to_rel((-0.005, 0.0, top + 0.005)),
                       half_size=(0.1, 0.1, 0.005), quat=tuple(yaw_quat(SAFE_YAW)))

    def static_obstacles(self) -> tuple[str, ...]:
        return ("safe_body/", "safe_door/")

    def sample_base_pose(self, rng):
        return centered_base_pose(rng, SCENE_CENTER, self.base_xy_range, self.base_yaw_range, self._placeable)

    @staticmethod
    def _placeable(pos, yaw) -> bool:
        """The safe and its door inside the PerAct bounds and clear of the robot's base, the safe's front and top
        within the Panda's reach."""
        hx, hy, _ = SAFE_HALF
        corners = world_xy(pos, yaw, [safe_to_rel((sx * hx, sy * hy, 0))[:2] for sx in (-1, 1) for sy in (-1, 1)])
        door = world_xy(pos, yaw, [safe_to_rel((*_door_point(u, -2 * hy), 0))[:2] for u in (0.0, -0.02)])
        front = world_xy(pos, yaw, [safe_to_rel((x, 0, 0))[:2] for x in (FRONT_X, INSERT_X)])
        return (within_scene_bounds(np.vstack([corners, door])) and within_reach(door, DOOR_CLEARANCE, np.inf)
                and within_reach(front, *FRONT_REACH) and within_reach(corners, *TOP_REACH))

    def init_episode(self, sim, variation, rng) -> None:
        # RLBench SpawnBoundary.sample: a yaw in [0, pi/2] (safe frame), then a position keeping the stack's
        # footprint inside the boundary.
        yaw = float(rng.uniform(0.0, np.pi / 2))
        ex = STACK_HALF[0] * abs(np.cos(yaw)) + STACK_HALF[1] * abs(np.sin(yaw))
        ey = STACK_HALF[0] * abs(np.sin(yaw)) + STACK_HALF[1] * abs(np.cos(yaw))
        x = rng.uniform(-(BOUNDARY_HALF[0] - ex), BOUNDARY_HALF[0] - ex)
        y = rng.uniform(-(BOUNDARY_HALF[1] - ey), BOUNDARY_HALF[1] - ey)
        pos, quat = self.to_world(sim, safe_to_rel((x, y, 2 * SAFE_HALF[2] + STACK_HALF[2] + 0.0005)),
                                  quat_rel=yaw_quat(SAFE_YAW + yaw))
        sim.set_free_pose("dollar_stack/", pos, quat)

    def success(self, sim) -> bool:
        return (sim.overlaps("dollar_stack/", f"success_detector{self.variation}")
                and sim.nothing_grasped("dollar_stack/"))

    def expert_keyframes(self, sim) -> list[Keyframe]:
        # Everything in the safe's frame (front at -x), then to the base frame.
        bpos, bquat = sim.body_pose(self.BASE)
        safe_rot = quat_to_matrix(quat_multiply(bquat, yaw_quat(SAFE_YAW)))
        safe_pos = bpos + quat_to_matrix(bquat) @ np.array([*SAFE_REL, 0.0])
        spos, squat = sim.body_pose("dollar_stack/")
        p = safe_rot.T @ (spos - safe_pos)  # settled stack, safe frame
        u = (safe_rot.T @ quat_to_matrix(squat))[:, 0]  # its long axis
        u = np.array([u[0], u[1], 0.0]) / np.hypot(u[0], u[1])
        z = np.array([0.0, 0.0, 1.0])
        c, s = np.cos(TILT), np.sin(TILT)

        def pose(pos_local, lead, gripper_open, ignore_collisions):
            # Tool z leans TILT from straight down toward ``lead``; the fingers close across it.
            quat = tool_quat(s * lead - c * z, np.cross(lead, z))
            world_quat = quat_multiply(quat_multiply(bquat, yaw_quat(SAFE_YAW)), quat)
            return Keyframe(safe_pos + safe_rot @ np.asarray(pos_local), world_quat, gripper_open, ignore_collisions)

        insert = np.array([INSERT_X, 0.0, TARGET_Z[self.variation]])
        # Insertion direction: the Panda cannot lean its hand down and straight away from its base near the table
        # (wrist joint 6 out of range), but can LEAD_OFF either side of that line (measured); we take the side
        # nearer the safe's axis, at most LEAD_MAX off it.
        radial = safe_rot.T @ (safe_pos + safe_rot @ insert - np.asarray(ROBOT_BASE_POS))
        r = np.arctan2(radial[1], radial[0])
        phi = min((r + LEAD_OFF, r - LEAD_OFF), key=lambda a: abs(np.angle(np.exp(1j * a))))
        phi = float(np.clip(np.angle(np.exp(1j * phi)), -LEAD_MAX, LEAD_MAX))
        into = np.array([np.cos(phi), np.sin(phi), 0.0])
        front = insert - (INSERT_X - FRONT_X) * into
        u = u if u @ into >= 0 else -u  # the stack's end that will face into the safe leads from the start
        grasp = np.array([p[0], p[1], p[2] - STACK_HALF[2] + GRASP_DZ])
        return [
            pose(grasp - 0.06 * (s * u - c * z), u, 1, 0),
            pose(grasp, u, 0, 0),
            pose((front[0], front[1], 2 * SAFE_HALF[2] + OUT_DZ), into, 0, 1),
            pose(front, into, 0, 0),
            pose(insert, into, 1, 1),
        ]


TASKS = (PutMoneyInSafe,)
