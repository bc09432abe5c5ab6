"""put_item_in_drawer (RLBench, PerAct fork): open a drawer of a chest and put the block from its top inside.

Sizes and poses from ``rlbench-tasks.md`` §4 (task-base 'rel' coordinates), rounded: the chest (0.383 x 0.3645 m
carcass, x -0.1665..0.2165, y -0.3645..0, 1 cm walls) stands on four 9 cm legs (square: a cylinder costs
~0.3 ms of software rendering per frame set, measured) and faces +y. Its three bays are
0.11 m tall and centred on RLBench's handle heights z = 0.163 / 0.283 / 0.403; the chest top is at z = 0.468. Each
drawer (0.355 x 0.35 x 0.10 m box plus a 0.375 x 0.116 m front panel, 0.34 kg) slides along +y on a prismatic
joint (0..0.30 m, 1 N of friction so it stays where it is left). Its handle is a 7.5 cm bar (1.5 cm diameter)
along x at y = 0.04: RLBench's anchor is at y = 0.021, ours stands 2.5 cm off the panel so the fingertips fit
around it. The item is RLBench's 4 cm, 0.064 kg cube on the chest top at (0.05, -0.15).

Success is RLBench's ``DetectedCondition(item, success_<drawer>)``: the item overlaps a 0.30 x 0.30 x 0.075 m box
above that drawer's floor, which moves with the drawer. The expert follows RLBench's 11 waypoints (wp0..wp10, the
drawer ones shifted by 0.12 m per level): grasp the handle (gripper pointing -y, fingers closing across the bar),
pull it 0.2 m and release, back off, pick the cube from the top and lower it into the open drawer. Changes, each
measured to be needed for reach (IK) with our Panda: the handle poses are pitched 25 deg down, the high waypoints
are at z = 0.58 instead of 0.613 and the back-off ends at y = 0.30 instead of 0.333. The spawn box
(x 0.11..0.20, y -0.08..0.03, RLBench's yaw +-22.5 deg) keeps the chest and the opened drawer inside the PerAct
bounds (x -0.19..0.54, y -0.50..0.41) and every waypoint reachable; nearer the robot, the elbow hit the chest top
while pulling the bottom drawer.
"""

from __future__ import annotations

import numpy as np

from ..articulated import JointDynamics, joint_name, moving_body, sliding
from ..props import add_sensor, attach_free, attach_static, box, compound
from ..task import Keyframe, Task

LEVELS = ("bottom", "middle", "top")
HANDLE_Z = (0.163, 0.283, 0.403)  # RLBench waypoint_anchor_<level> heights = bay centres
BAY_HALF = 0.055
X0, X1, BACK = -0.1665, 0.2165, -0.3645  # carcass outer extent (its front is y = 0)
TOP = 0.468
WALL = 0.01
HANDLE_Y = 0.04
PULL = 0.2  # RLBench wp2 -> wp3
BACKOFF = 0.30  # RLBench wp4: 0.333; 6 cm past wp3 already clears the open fingers of the bar
HIGH_Z = 0.58  # RLBench wp0/wp5/wp9: 0.613, out of the arm's reach over most placements (measured)
ITEM_HALF = 0.02
ITEM_REL = (0.05, -0.15)
DRAWER = JointDynamics(frictionloss=1.0, damping=2.0, armature=0.05, range=(0.0, 0.30))
_WOOD = (0.62, 0.45, 0.3)
_DARK_WOOD = (0.45, 0.31, 0.2)
_STEEL = (0.6, 0.62, 0.65)
TOP_DOWN = (180.0, 0.0, 90.0)  # RLBench wp0/wp5..wp10: pointing down, fingers across the drawer's width (x)
# RLBench wp1..wp4 point level along -y (rpy (90, 0, 0)) with the fingers closing vertically; pitching the tool
# 25 deg down about the bar's axis leaves the pinch on the round bar as it is and brought most placements with
# negative yaw into the arm's reach (measured).
LEVEL = (115.0, 0.0, 0.0)


def chest():
    cx, hx, cy, hy = (X0 + X1) / 2, (X1 - X0) / 2, BACK / 2, -BACK / 2
    z0 = HANDLE_Z[0] - BAY_HALF - WALL  # bottom panel
    parts = [
        dict(type="box", size=(WALL / 2, hy, (TOP - z0) / 2), pos=(X0 + WALL / 2, cy, (TOP + z0) / 2)),
        dict(type="box", size=(WALL / 2, hy, (TOP - z0) / 2), pos=(X1 - WALL / 2, cy, (TOP + z0) / 2)),
        dict(type="box", size=(hx, WALL / 2, (TOP - z0) / 2), pos=(cx, BACK + WALL / 2, (TOP + z0) / 2)),
        dict(type="box", size=(hx, hy, WALL / 2), pos=(cx, cy, TOP - WALL / 2)),
        dict(type="box", size=(hx, hy, WALL / 2), pos=(cx, cy, z0 + WALL / 2)),
    ]
    for z in HANDLE_Z[1:]:  # shelves between the bays
        parts.append(dict(type="box", size=(hx, hy, WALL / 2), pos=(cx, cy, z - BAY_HALF - WALL / 2)))
    for x in (X0 + 0.02, X1 - 0.02):
        for y in (BACK + 0.02, -0.02):
            parts.append(dict(type="box", size=(0.0075, 0.0075, z0 / 2), pos=(x, y, z0 / 2)))
    for p in parts:
        p["rgba"] = _WOOD
    return compound("drawer_frame", parts)


def drawer(level: int):
    """A drawer in its closed pose, in rel coordinates (the slide joint's origin is the task base)."""
    zc = HANDLE_Z[level]
    zb = zc - BAY_HALF + 0.003  # drawer bottom
    h, t = 0.10, 0.008
    cx, hx = (X0 + X1) / 2, (X1 - X0) / 2 - WALL - 0.004
    y0, y1 = BACK + WALL + 0.005, 0.0
    cy, hy = (y0 + y1) / 2, (y1 - y0) / 2
    parts = [
        dict(type="box", size=(hx, hy, t / 2), pos=(cx, cy, zb + t / 2), mass=0.1),  # floor
        dict(type="box", size=(t / 2, hy, h / 2), pos=(cx - hx + t / 2, cy, zb + h / 2), mass=0.04),
        dict(type="box", size=(t / 2, hy, h / 2), pos=(cx + hx - t / 2, cy, zb + h / 2), mass=0.04),
        dict(type="box", size=(hx, t / 2, h / 2), pos=(cx, y0 + t / 2, zb + h / 2), mass=0.04),
        dict(type="box", size=(hx + WALL, 0.00725, BAY_HALF + 0.003), pos=(cx, 0.00725, zc), mass=0.1,
             rgba=_DARK_WOOD),  # front panel covering the bay
        dict(type="cylinder", size=(0.0075,), fromto=(cx - 0.0375, HANDLE_Y, zc, cx + 0.0375, HANDLE_Y, zc),
             rgba=_STEEL, mass=0.01),  # handle bar
    ]
    for x in (cx - 0.03, cx + 0.03):  # the bar's two mounts
        parts.append(dict(type="box", size=(0.005, (HANDLE_Y - 0.0145) / 2, 0.005),
                          pos=(x, (HANDLE_Y + 0.0145) / 2, zc), rgba=_STEEL, mass=0.005))
    for p in parts:
        p.setdefault("rgba", _WOOD)
    prop = sliding(f"drawer_{LEVELS[level]}", parts, DRAWER, axis=(0, 1, 0), joint="joint")
    # RLBench success_<level>: 0.30 x 0.30 x 0.075 above the drawer floor, moving with the drawer.
    add_sensor(moving_body(prop), f"success_{LEVELS[level]}", pos=(cx, cy, zb + t + 0.0375),
               half_size=(0.15, 0.15, 0.0375))
    return prop


class PutItemInDrawer(Task):
    name = "put_item_in_drawer"
    num_variations = 3
    variation_names = LEVELS
    templates = (
        "put the item in the %s drawer",
        "put the block away in the %s drawer",
        "open the %s drawer and place the block inside of it",
        "leave the block in the %s drawer",
    )
    base_yaw_range = (-np.pi / 8, np.pi / 8)
    base_xy_range = ((0.11, 0.20), (-0.08, 0.03))
    graspables = ("item",)

    def build(self, arena, base) -> None:
        attach_static(base, chest())
        for level in range(len(LEVELS)):
            attach_static(base, drawer(level))
        attach_free(arena, box("item", (ITEM_HALF,) * 3, rgba=(0.1, 0.6, 0.2), mass=0.064), pos=(0, 0, -1))

    def static_obstacles(self) -> tuple[str, ...]:
        return ("drawer_frame/",)

    def init_episode(self, sim, variation, rng) -> None:
        for level in LEVELS:
            sim.set_joint_qpos(joint_name(f"drawer_{level}", "joint"), 0.0)
        pos, quat = self.to_world(sim, (*ITEM_REL, TOP + ITEM_HALF + 0.0005))
        sim.set_free_pose("item/", pos, quat)

    @staticmethod
    def sensor(level: int) -> str:
        """Full name of the success volume of a drawer (it moves with the drawer)."""
        return f"drawer_{LEVELS[level]}/success_{LEVELS[level]}"

    def success(self, sim) -> bool:
        return bool(sim.overlaps("item/", self.sensor(self.variation)))

    def expert_keyframes(self, sim) -> list[Keyframe]:
        dz = HANDLE_Z[self.variation] - HANDLE_Z[0]
        x = 0.025  # RLBench anchor x

        def kf(pos, rpy, gripper_open, ignore_collisions=0):
            # symmetric=False: with tool x along base y, the canonical flip would switch at base yaw 0 and split
            # the rotation labels of one grasp into two.
            return self.keyframe(sim, pos, rpy, gripper_open, ignore_collisions, symmetric=False)

        high = (0.100, 0.145, HIGH_Z)
        return [
            kf(high, TOP_DOWN, 1),  # wp0
            kf((x, 0.108, 0.163 + dz), LEVEL, 1),  # wp1 pre-grasp in front of the handle
            kf((x, HANDLE_Y, 0.163 + dz), LEVEL, 0, 1),  # wp2 grasp the handle
            kf((x, HANDLE_Y + PULL, 0.163 + dz), LEVEL, 1, 1),  # wp3 pull, release
            kf((x, BACKOFF, 0.163 + dz), LEVEL, 1),  # wp4 back off
            kf(high, TOP_DOWN, 1),  # wp5
            kf((*ITEM_REL, 0.575), TOP_DOWN, 1),  # wp6 above the item
            kf((*ITEM_REL, 0.500), TOP_DOWN, 0),  # wp7 grasp it
            kf((*ITEM_REL, 0.575), TOP_DOWN, 0, 1),  # wp8 lift
            kf(high, TOP_DOWN, 0),  # wp9 over the open drawer
            kf((x, 0.145, 0.201 + dz), TOP_DOWN, 1),  # wp10 lower into it and release
        ]


TASKS = (PutItemInDrawer,)
