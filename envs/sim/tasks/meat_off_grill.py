"""meat_off_grill (RLBench): take the chicken or the steak off the grill and put it down next to the grill.

RLBench's ``meat_off_grill.ttm`` is not available (``rlbench-tasks.md`` §6), so the scene is our own, sized like
the grill of ``open_grill.ttm`` but lower and without a lid (a raised lid at the back would leave the hand's
20 cm wide underside about 2.5 cm of room over the meat): a 0.26 x 0.38 m barbecue tub on four legs, grate at
0.15 m with a 1.5 cm rim, centred on the task base. The chicken (a drumstick: capsule of radius 2.4 cm plus a
bone, 0.2 kg) and the steak (0.06 x 0.10 x 0.03 m slab, 0.25 kg; RLBench's masses are unknown) lie on the grate
side by side along y, long axes along y, at fixed base-frame poses as in RLBench (only the base is randomized).
The "next to grill" success volume is a 0.18 x 0.18 x 0.10 m box on the table beside the grill's -y side (its
geometry is unknown in RLBench). Success (RLBench): nothing grasped and the chosen meat overlaps that volume.
The expert follows the pattern of RLBench's waypoints (only wp1 is known: the grasp at the meat's x, y): above
the meat, grasp from the top across its width, lift, above the side region, lower and release (5 keyframes,
PerAct's count).

Placement: yaw in [-pi, pi] (RLBench's default); the scene centre is drawn in ``base_xy_range`` and redrawn while
the scene leaves the PerAct bounds or the meat or the side region leave the Panda's comfortable reach (RLBench
rejects placements whose waypoints fail).
"""

from __future__ import annotations

import numpy as np

from ...geometry import quat_to_matrix
from ..placement import centered_base_pose, within_reach, within_scene_bounds, world_xy
from ..props import add_sensor, attach_free, attach_static, compound
from ..skills import grasp_sequence, place_sequence
from ..task import Keyframe, Task

GRATE_Z = 0.15  # grate top above the table
GRILL_HALF = (0.13, 0.19)
RIM = 0.015
MEAT_Y = {"chicken": -0.075, "steak": 0.075}  # rel y on the grate (x = 0)
CHICKEN_R = 0.024
STEAK_HALF = (0.03, 0.05, 0.015)
REST_Z = {"chicken": CHICKEN_R, "steak": STEAK_HALF[2]}  # body origin above what the meat lies on
# TCP height above the meat's bottom at the grasp: the chicken's axis; the steak's middle plus 5.5 mm so the
# fingertips (0.9 cm below the TCP) stay 1.15 cm above the grate, beyond the planner's 1 cm collision margin
# (nearer, the collision-aware descent stopped short of the grasp, measured).
GRASP_DZ = {"chicken": CHICKEN_R, "steak": STEAK_HALF[2] + 0.0055}
SIDE_REL = (0.0, -0.31)  # centre of the "next to grill" region
SCENE_CENTER = (0.0, -0.1)
REACH = (0.32, 0.75)  # m from the robot's base (horizontal) for the meat and the side region
LIFT = 0.11  # the carried steak clears the chicken and the rim (the planner keeps 6 cm over the grill)
_DARK = (0.16, 0.16, 0.17)
_STEEL = (0.62, 0.63, 0.66)


def grill():
    hx, hy = GRILL_HALF
    tub_h = 0.04
    parts = [dict(type="box", size=(hx, hy, tub_h), pos=(0, 0, GRATE_Z - tub_h), rgba=_DARK)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg_h = (GRATE_Z - 2 * tub_h) / 2
            parts.append(dict(type="box", size=(0.012, 0.012, leg_h), pos=(sx * (hx - 0.03), sy * (hy - 0.03), leg_h),
                              rgba=_DARK))
    for s in (-1, 1):  # rim
        parts.append(dict(type="box", size=(0.005, hy, RIM / 2), pos=(s * (hx - 0.005), 0, GRATE_Z + RIM / 2),
                          rgba=_DARK))
        parts.append(dict(type="box", size=(hx, 0.005, RIM / 2), pos=(0, s * (hy - 0.005), GRATE_Z + RIM / 2),
                          rgba=_DARK))
    for y in np.arange(-0.16, 0.161, 0.032):  # grate bars: visual only, the tub top carries the meat
        parts.append(dict(type="box", size=(hx - 0.012, 0.004, 0.0015), pos=(0, float(y), GRATE_Z + 0.0005),
                          rgba=_STEEL, contype=0, conaffinity=0, mass=0))
    return compound("grill", parts, semantic="grill")


def chicken():
    meat, bone = (0.80, 0.52, 0.22), (0.93, 0.90, 0.82)
    parts = [
        dict(type="capsule", size=(CHICKEN_R, 0.028), pos=(0, -0.01, 0), quat=(0.7071068, 0.7071068, 0, 0),
             rgba=meat, mass=0.17),
        dict(type="capsule", size=(0.009, 0.024), pos=(0, 0.056, 0), quat=(0.7071068, 0.7071068, 0, 0),
             rgba=bone, mass=0.03),
    ]
    return compound("chicken", parts, semantic="chicken")


def steak():
    parts = [dict(type="box", size=STEAK_HALF, rgba=(0.55, 0.16, 0.12), mass=0.22),
             dict(type="box", size=(0.004, STEAK_HALF[1] - 0.006, STEAK_HALF[2] - 0.001),
                  pos=(STEAK_HALF[0] - 0.003, 0, 0), rgba=(0.92, 0.86, 0.74), mass=0.03)]  # fat rim
    return compound("steak", parts, semantic="steak")


class MeatOffGrill(Task):
    name = "meat_off_grill"
    num_variations = 2
    variation_names = ("chicken", "steak")
    templates = (
        "take the %s off the grill",
        "pick up the %s and place it next to the grill",
        "remove the %s from the grill and set it down to the side",
    )
    base_yaw_range = (-np.pi, np.pi)
    #: spawn box of the scene centre SCENE_CENTER (not of the base origin), world xy; see sample_base_pose
    base_xy_range = ((0.0, 0.45), (-0.3, 0.3))
    graspables = ("chicken", "steak")

    def build(self, arena, base) -> None:
        attach_static(base, grill())
        attach_free(arena, chicken(), pos=(0, 0, -1))
        attach_free(arena, steak(), pos=(0.5, 0, -1))
        add_sensor(base, "success", pos=(*SIDE_REL, 0.05), half_size=(0.09, 0.09, 0.05))

    def static_obstacles(self) -> tuple[str, ...]:
        return ("grill/",)

    def sample_base_pose(self, rng):
        return centered_base_pose(rng, SCENE_CENTER, self.base_xy_range, self.base_yaw_range, self._placeable)

    @staticmethod
    def _placeable(pos, yaw) -> bool:
        """The grill and the side region inside the PerAct bounds, the meat and the side region within reach."""
        hx, hy = GRILL_HALF
        footprint = [(sx * hx, sy * hy) for sx in (-1, 1) for sy in (-1, 1)]
        footprint += [(SIDE_REL[0] + sx * 0.09, SIDE_REL[1] + sy * 0.09) for sx in (-1, 1) for sy in (-1, 1)]
        targets = [(0.0, y) for y in MEAT_Y.values()] + [SIDE_REL]
        return within_scene_bounds(world_xy(pos, yaw, footprint)) and within_reach(world_xy(pos, yaw, targets), *REACH)

    def init_episode(self, sim, variation, rng) -> None:
        for meat, y in MEAT_Y.items():
            pos, quat = self.to_world(sim, (0.0, y, GRATE_Z + REST_Z[meat] + 0.0005))
            sim.set_free_pose(f"{meat}/", pos, quat)

    def success(self, sim) -> bool:
        meat = self.variation_names[self.variation]
        return sim.overlaps(f"{meat}/", "success") and sim.nothing_grasped(f"{meat}/")

    def expert_keyframes(self, sim) -> list[Keyframe]:
        meat = self.variation_names[self.variation]
        # The meat's settled pose in the base frame (RLBench copies the meat's x, y into wp1).
        bpos, bquat = sim.body_pose(self.BASE)
        rel = quat_to_matrix(bquat).T @ (sim.body_pose(f"{meat}/")[0] - bpos)
        grasp = (rel[0], rel[1], rel[2] - REST_Z[meat] + GRASP_DZ[meat])
        # Pointing down, fingers closing along the base x axis (across the meat's width).
        rpy = (180.0, 0.0, 90.0)
        place = (SIDE_REL[0], SIDE_REL[1], GRASP_DZ[meat] + 0.006)  # released 6 mm above the table
        return (grasp_sequence(self, sim, grasp, rpy, approach=0.08, lift=LIFT)
                + place_sequence(self, sim, place, rpy, approach=0.08))


TASKS = (MeatOffGrill,)
