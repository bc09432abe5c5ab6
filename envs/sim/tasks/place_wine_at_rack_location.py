"""place_wine_at_rack_location (RLBench, PerAct fork): put a standing wine bottle into a named slot of a rack.

Sizes and poses from ``rlbench-tasks.md`` §8 (task-base 'rel' coordinates): the bottle (0.06 m diameter x
0.18 m body plus a 0.024 m neck, 0.246 m tall, 0.543 kg, RLBench's mass) stands at rel (0.099, -0.284); the
rack (0.36 x 0.24 m, at rel (0.05, 0.275)) holds bottles lying along y in three slots at x 0.051 (middle),
0.170 (left) and -0.065 (right), axis height 0.113. The success volumes are RLBench's cylinders (radius 0.02,
from y 0.175 to 0.375 along each slot axis), tested with :func:`nsactor.envs.sim.placement.overlaps_cylinder`.
Success: the bottle overlaps the named slot's cylinder and nothing is grasped. The bottle ends lying in the
rack along the slot, as in RLBench (not upright). Our rack is open from above: per slot two V cradles (front
and back) of boards on two cross beams, and two end panels.

Expert (5 keyframes, RLBench's count): a horizontal side grasp (8 cm pre-grasp behind the bottle, close at its
centre of mass), lift 0.2 m, turn the bottle horizontal on the way to above the slot, lower it into the cradles
and release (neck toward the rack front, as RLBench's). RLBench grasps the neck and slides the bottle in along
+y from in front of the slot (``_move_to_rack``); held by friction only, a bottle grasped at the neck pivoted
several cm in the fingers while turning (measured), and the hand (20 cm wide) does not fit between the slot's
neighbours, so we grasp the body and lower the bottle in from above.

Placement: yaw in [-pi/4, pi/4] (RLBench); the scene centre (rel SCENE_CENTER) is drawn uniformly in
``base_xy_range`` and redrawn while the scene leaves the PerAct bounds or a slot or the bottle leaves the Panda's
comfortable reach (RLBench rejects placements whose waypoints fail).
"""

from __future__ import annotations

import numpy as np

from ...geometry import quat_to_matrix
from ..arena import ROBOT_BASE_POS
from ..placement import (
    add_cylinder_sensor,
    centered_base_pose,
    overlaps_cylinder,
    tool_quat,
    within_reach,
    within_scene_bounds,
    world_xy,
)
from ..props import attach_free, attach_static, compound
from ..task import Keyframe, Task

BOTTLE_REL = (0.099, -0.284)
BOTTLE_R = 0.03
GRASP_Z = 0.105  # the bottle's centre of mass above its bottom
RACK_REL = (0.05, 0.275)
SLOT_X = {"middle": 0.051, "left": 0.170, "right": -0.065}
SLOT_Z = 0.113  # slot axis height (RLBench sensors)
GRASP_Y = 0.28  # rel y of the bottle's centre of mass once in the rack: bottom at 0.385, neck tip at 0.139
CRADLE_Y = (0.225, 0.345)  # rel y of the two V cradles, clear of the hand at GRASP_Y (+-3.2 cm)
V_ANGLE = np.radians(40.0)  # cradle boards touch the bottle 40 deg either side of its lowest line
LIFT = 0.2
APPROACH_OFFSET = np.radians(40.0)  # side-grasp direction, clockwise of the line from the robot's base
# Horizontal distance from the robot's base (m): nearer slots fold the elbow onto its limit (0.26 m failed,
# 0.28 m held), farther bottles are out of reach for the side grasp (measured).
SLOT_REACH = (0.30, 0.78)
BOTTLE_REACH = (0.38, 0.79)
SCENE_CENTER = (0.075, 0.04)
FOOTPRINT = [(RACK_REL[0] + sx * 0.18, RACK_REL[1] + sy * 0.125) for sx in (-1, 1) for sy in (-1, 1)] + [
    (BOTTLE_REL[0] + sx * BOTTLE_R, BOTTLE_REL[1] + sy * BOTTLE_R) for sx in (-1, 1) for sy in (-1, 1)]
_WOOD = (0.55, 0.37, 0.22)
_GLASS = (0.08, 0.28, 0.12)


def bottle():
    parts = [
        dict(type="cylinder", size=(BOTTLE_R, 0.09), pos=(0, 0, 0.09), rgba=_GLASS, mass=0.475),
        dict(type="cylinder", size=(0.021, 0.008), pos=(0, 0, 0.188), rgba=_GLASS, mass=0.025),
        dict(type="cylinder", size=(0.012, 0.025), pos=(0, 0, 0.221), rgba=_GLASS, mass=0.043),
        # the label: visual only (curved geoms are the costly ones to render, so no more decoration)
        dict(type="cylinder", size=(BOTTLE_R + 0.0005, 0.035), pos=(0, 0, 0.085), rgba=(0.9, 0.85, 0.7),
             contype=0, conaffinity=0, mass=0),
    ]
    return compound("wine_bottle", parts, semantic="wine bottle")


def rack():
    """Two cross beams carrying a V cradle per slot at each end, plus two end panels (rack frame at RACK_REL)."""
    parts = []
    for y in CRADLE_Y:
        ry = y - RACK_REL[1]
        parts.append(dict(type="box", size=(0.165, 0.012, 0.015), pos=(0, ry, 0.063), rgba=_WOOD))
        for x in SLOT_X.values():
            rx = x - RACK_REL[0]
            for side in (-1, 1):
                n = np.array([-side * np.sin(V_ANGLE), np.cos(V_ANGLE)])  # board normal toward the slot axis
                contact = np.array([rx, SLOT_Z]) - BOTTLE_R * n
                c = contact - 0.004 * n
                phi = side * V_ANGLE  # about y: local z -> (sin(-phi), cos) = n
                parts.append(dict(type="box", size=(0.014, 0.012, 0.004), pos=(c[0], ry, c[1]),
                                  quat=(np.cos(-phi / 2), 0, np.sin(-phi / 2), 0), rgba=_WOOD))
    for sx in (-1, 1):
        parts.append(dict(type="box", size=(0.008, 0.12, 0.045), pos=(sx * 0.172, 0, 0.045), rgba=_WOOD))
    return compound("wine_rack", parts, semantic="wine rack")


class PlaceWineAtRackLocation(Task):
    name = "place_wine_at_rack_location"
    num_variations = 3
    variation_names = ("middle", "left", "right")
    templates = (
        "stack the wine bottle to the %s of the rack",
        "slide the bottle onto the %s part of the rack",
        "put the wine on the %s",
        "leave the wine on the %s section of the shelf",
        "grasp the bottle and put it away on the %s",
    )
    base_yaw_range = (-np.pi / 4, np.pi / 4)
    #: spawn box of the scene centre SCENE_CENTER (not of the base origin), world xy; see sample_base_pose
    base_xy_range = ((0.0, 0.45), (-0.3, 0.3))
    graspables = ("wine_bottle",)

    def build(self, arena, base) -> None:
        attach_free(arena, bottle(), pos=(0, 0, -1))
        attach_static(base, rack(), pos=(*RACK_REL, 0.0))
        for loc, x in SLOT_X.items():  # axis along base y: rotate the cylinder's z by -90 deg about x
            add_cylinder_sensor(base, f"success_{loc}", pos=(x, 0.275, SLOT_Z), radius=0.02, half_length=0.1,
                                quat=(np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0))

    def static_obstacles(self) -> tuple[str, ...]:
        return ("wine_rack/",)

    def sample_base_pose(self, rng):
        return centered_base_pose(rng, SCENE_CENTER, self.base_xy_range, self.base_yaw_range, self._placeable)

    @staticmethod
    def _placeable(pos, yaw) -> bool:
        """The scene inside the PerAct bounds and every slot and the bottle within the Panda's reach."""
        slots = world_xy(pos, yaw, [(x, GRASP_Y) for x in SLOT_X.values()])
        return (within_scene_bounds(world_xy(pos, yaw, FOOTPRINT)) and within_reach(slots, *SLOT_REACH)
                and within_reach(world_xy(pos, yaw, BOTTLE_REL), *BOTTLE_REACH))

    def init_episode(self, sim, variation, rng) -> None:
        pos, quat = self.to_world(sim, (*BOTTLE_REL, 0.0005))
        sim.set_free_pose("wine_bottle/", pos, quat)

    def success(self, sim) -> bool:
        loc = self.variation_names[self.variation]
        return overlaps_cylinder(sim, "wine_bottle/", f"success_{loc}") and sim.nothing_grasped("wine_bottle/")

    def _kf(self, sim, pos_rel, quat_rel, gripper_open: int, ignore_collisions: int) -> Keyframe:
        pos, quat = self.to_world(sim, pos_rel, quat_rel=quat_rel)
        return Keyframe(pos, quat, gripper_open, ignore_collisions)

    def expert_keyframes(self, sim) -> list[Keyframe]:
        bpos, bquat = sim.body_pose(self.BASE)
        rot = quat_to_matrix(bquat)
        b = rot.T @ (sim.body_pose("wine_bottle/")[0] - bpos)  # settled bottle, base frame
        x, y, z = np.eye(3)
        # Side grasp, horizontal (a pitched hand hit the bottle above the grasp), any direction around the
        # bottle: we come in APPROACH_OFFSET clockwise of the line from the robot's base, where the Panda's
        # wrist has the most room (measured). Tool x points down. Place: pointing down, fingers across the slot
        # (x), tool x along +y. The bottle keeps its axis along tool x, so it ends lying along y with its neck
        # toward -y (the rack front).
        radial = b - rot.T @ (np.asarray(ROBOT_BASE_POS) - bpos)  # robot base -> bottle, base frame
        a = np.arctan2(radial[1], radial[0]) - APPROACH_OFFSET
        approach = np.array([np.cos(a), np.sin(a), 0.0])
        q_side = tool_quat(approach, np.cross(z, approach))
        q_down = tool_quat(-z, x)
        grasp = np.array([b[0], b[1], GRASP_Z])
        slot = np.array([SLOT_X[self.variation_names[self.variation]], GRASP_Y, SLOT_Z + 0.003])
        return [
            self._kf(sim, grasp - 0.08 * approach, q_side, 1, 0),
            self._kf(sim, grasp, q_side, 0, 0),
            self._kf(sim, grasp + LIFT * z, q_side, 0, 1),
            self._kf(sim, slot + 0.12 * z, q_down, 0, 0),
            self._kf(sim, slot, q_down, 1, 1),
        ]


TASKS = (PlaceWineAtRackLocation,)
