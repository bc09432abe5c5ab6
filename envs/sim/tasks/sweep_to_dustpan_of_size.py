"""sweep_to_dustpan_of_size ("sweep to dustpan", RLBench, PerAct fork): sweep five dirt pieces into a dustpan.

Layout from ``rlbench-tasks.md`` §5 (task-base 'rel' coordinates): a 0.1 x 0.1 x 0.5 m broom holder at
(-0.175, 0.376); the broom leans on the holder's top edge with its head on the table, the handle at 24 deg from
vertical (RLBench 23.9) and its axis passing through RLBench's grasp point (-0.170, 0.235, 0.325); five 1 cm dirt
cubes at (0.05, -0.05), (0.025, 0), (0, -0.05), (0.05, 0), (0, -0.075); the tall dustpan (0.274 x 0.218 x 0.089,
0.6 m handle) with its mouth at y = -0.191 facing +y and the short one (0.164 x 0.131 x 0.053, 0.36 m handle)
with its mouth at y = 0.138 facing -y. Variation 0 ('tall') / 1 ('short') names the dustpan; success: all five
dirt pieces overlap that dustpan's success volume (tall: 0.25 x 0.15 x 0.05 at (0, -0.275); short:
0.15 x 0.09 x 0.03 at (0.041, 0.187)).

Deviations (our grasp holds by friction only, RLBench parents the broom to the gripper):
- the broom is light (0.1 kg, RLBench 0.445 kg) with a 2.4 cm square handle (RLBench 1.1 cm) fixed to the head at
  24 deg, so the head stays level while the broom is held at its holder pose; the expert grasps the handle where
  it passes above the broom's centre of mass (no gravity torque on the grasp), from the side away from the holder,
  the tool 40 deg from vertical (RLBench 20 deg), and plans the broom head's pose, not the TCP's (``tools.py``);
- dirt pieces weigh 3 g (RLBench ~0 kg) with friction 0.5, so a pushed cube slides instead of tipping;
- each dustpan floor is a 6 deg ramp whose front edge lies at the table surface (a lip the dirt slides up), and the
  side walls start 3.5 cm behind the mouth so the broom head, as wide as the tall pan, can reach into it;
- the handles' directions are not recorded: the tall one leans back 5 deg, the short one 30 deg from vertical;
- the short success volume is not tilted (RLBench: 3.5 deg); the expert has six keyframes (RLBench five: approach,
  grasp, then the sweep; we also lift the broom out of the holder and lower it behind the dirt, so the head never
  drags over the dirt); the sweep ends with the head 2.5 cm inside the mouth (RLBench's TCP path is kept in
  spirit: tall sweeps toward -y, short toward +y, the broom keeping its holder orientation).
"""

from __future__ import annotations

import numpy as np
from dm_control import mjcf

from ...geometry import euler_xyz_deg_to_quat, matrix_to_quat, quat_to_matrix
from ..arena import ROBOT_BASE_POS
from ..props import add_sensor, attach_free, attach_static, box, compound, yaw_quat
from ..task import Keyframe, Task
from ..tools import compose, relative_pose, sample_layout_pose, tcp_for_tool_pose

LEAN_DEG = 24.0
HEAD_HALF = (0.131, 0.019, 0.019)
HANDLE_HALF = (0.012, 0.012, 0.30)
HEAD_MASS, HANDLE_MASS = 0.03, 0.07
HOLDER_REL, HOLDER_HALF = (-0.175, 0.376), (0.05, 0.05, 0.25)
BROOM_X = -0.171  # RLBench
DIRT_REL = ((0.05, -0.05), (0.025, 0.0), (0.0, -0.05), (0.05, 0.0), (0.0, -0.075))
DIRT_HALF, DIRT_MASS, DIRT_FRICTION = 0.005, 0.003, (0.5, 0.005, 0.0001)
# (name, mouth rel xy, yaw of the pan's inward axis, outer width, depth, wall height, handle length,
#  success centre, success half size)
PANS = (
    ("tall", (0.0, -0.191), np.pi, 0.274, 0.218, 0.089, 0.6, (0.0, -0.275, 0.025), (0.125, 0.075, 0.025)),
    ("short", (0.044, 0.138), 0.0, 0.164, 0.131, 0.053, 0.36, (0.041, 0.187, 0.015), (0.075, 0.045, 0.015)),
)
RAMP_DEG = 6.0
WALL_SETBACK = 0.035
# Sweep plan, broom head centre (rel): x over the dirt cluster; start behind the dirt, end with the head's front
# face 2.5 cm inside the pan's mouth; HEAD_CLEARANCE above the table while sweeping, HOVER when moving over.
SWEEP_X = 0.025
SWEEP_Y = {"tall": (0.03, -0.197), "short": (-0.11, 0.144)}
HEAD_CLEARANCE = 0.003
HOVER = 0.05
LIFT = 0.05
APPROACH = 0.08
# RLBench grasps with the tool 20 deg from vertical, the handle diagonal between the fingers; at 20 deg our thicker
# handle would touch the hand's underside, and perpendicular to the handle (66 deg) the arm often could not track
# the turn from home (measured).
GRASP_TILT_DEG = 40.0


def broom() -> mjcf.RootElement:
    lean = np.radians(LEAN_DEG)
    axis = np.array([0.0, np.sin(lean), np.cos(lean)])
    handle_pos = np.array([0.0, 0.0, HEAD_HALF[2] - 0.01]) + HANDLE_HALF[2] * axis
    parts = [
        dict(type="box", size=HEAD_HALF, rgba=(0.25, 0.2, 0.55), mass=HEAD_MASS),
        dict(type="box", size=HANDLE_HALF, pos=handle_pos, quat=euler_xyz_deg_to_quat((-LEAN_DEG, 0, 0)),
             rgba=(0.75, 0.6, 0.35), mass=HANDLE_MASS),
    ]
    return compound("broom", parts)


def dustpan(name: str, width: float, depth: float, height: float, handle: float) -> mjcf.RootElement:
    """A dustpan in its own frame: mouth edge along x at y = 0 on the table, interior toward +y."""
    a, t = np.radians(RAMP_DEG), 0.002
    normal = np.array([0.0, -np.sin(a), np.cos(a)])
    top = np.array([0.0, 0.5 * depth * np.cos(a), -0.0005 + 0.5 * depth * np.sin(a)])
    grey = (0.35, 0.55, 0.4) if name.endswith("tall") else (0.55, 0.4, 0.35)
    wall_len = depth - WALL_SETBACK
    parts = [dict(type="box", size=(0.5 * width, 0.5 * depth, t), pos=top - t * normal,
                  quat=euler_xyz_deg_to_quat((RAMP_DEG, 0, 0)), rgba=grey)]
    for sx in (-1, 1):
        parts.append(dict(type="box", size=(0.003, 0.5 * wall_len, 0.5 * height), rgba=grey,
                          pos=(sx * (0.5 * width - 0.003), depth - 0.5 * wall_len, 0.5 * height)))
    parts.append(dict(type="box", size=(0.5 * width, 0.003, 0.5 * height), pos=(0, depth - 0.003, 0.5 * height),
                      rgba=grey))
    tilt = np.radians(5.0 if handle > 0.5 else 30.0)  # handle leaning back from vertical
    direction = np.array([0.0, np.sin(tilt), np.cos(tilt)])
    parts.append(dict(type="box", size=(0.01, 0.01, 0.5 * handle), rgba=(0.2, 0.2, 0.22),  # boxes render fastest
                      pos=np.array([0.0, depth, height]) + 0.5 * handle * direction,
                      quat=euler_xyz_deg_to_quat((-np.degrees(tilt), 0, 0))))
    return compound(name, parts)


class SweepToDustpanOfSize(Task):
    name = "sweep_to_dustpan_of_size"
    num_variations = 2
    variation_names = ("tall", "short")
    templates = (
        "sweep dirt to the %s dustpan",
        "sweep the dirt up into the %s dustpan",
        "use the broom to brush the dirt into the %s dustpan",
        "clean up the dirt with the %s pan",
    )
    base_yaw_range = (-np.pi, np.pi)
    graspables = ("broom",)
    # Layout centre and the box it is drawn in (world xy): the scene (handle tops aside) then stays inside the PerAct
    # bounds for every yaw. Placements that put the holder, the dustpan handles or the dirt too close to the robot's
    # base are redrawn (RLBench rejects placements where the task collides with the arm or a waypoint is
    # unreachable; a handle there hit the arm, and near the base the short sweep ran into joint limits, measured).
    LAYOUT_CENTER = (-0.08, 0.0)
    CENTER_BOX = ((0.16, 0.24), (-0.04, 0.04))
    # (rel xy, metres from the robot's base): holder, dirt, the tall and short handles' tops
    MIN_ROBOT_DIST = ((HOLDER_REL, 0.4), ((0.025, -0.04), 0.42), ((0.0, -0.46), 0.3), ((0.044, 0.45), 0.3))

    def build(self, arena, base) -> None:
        attach_static(base, box("broom_holder", HOLDER_HALF, rgba=(0.5, 0.35, 0.25), mass=None),
                      pos=(*HOLDER_REL, HOLDER_HALF[2]))
        attach_free(arena, broom(), pos=(0, 0, -1))
        for i in range(len(DIRT_REL)):
            attach_free(arena, box(f"dirt{i}", (DIRT_HALF,) * 3, rgba=(0.3, 0.22, 0.12), mass=DIRT_MASS,
                                   friction=DIRT_FRICTION), pos=(0.1 * i, 0, -2))
        for size, mouth, yaw, width, depth, height, handle, s_pos, s_half in PANS:
            attach_static(base, dustpan(f"dustpan_{size}", width, depth, height, handle), pos=(*mouth, 0.0),
                          quat=yaw_quat(yaw))
            add_sensor(base, f"success_{size}", pos=s_pos, half_size=s_half)

    def static_obstacles(self) -> tuple[str, ...]:
        return ("broom_holder/", "dustpan_tall/", "dustpan_short/")

    def sample_base_pose(self, rng):
        robot = ROBOT_BASE_POS[:2]
        return sample_layout_pose(rng, self.base_yaw_range, self.LAYOUT_CENTER, self.CENTER_BOX,
                                  keep_away=tuple((rel, robot, dist) for rel, dist in self.MIN_ROBOT_DIST))

    @staticmethod
    def broom_head_y() -> float:
        """Head centre y at which the handle's +y face touches the holder's top edge (head flat on the table)."""
        lean = np.radians(LEAN_DEG)
        edge_y, edge_z = HOLDER_REL[1] - HOLDER_HALF[1], 2 * HOLDER_HALF[2]
        axis_z0 = 2 * HEAD_HALF[2] - 0.01  # the handle axis starts 1 cm inside the head's top
        return edge_y - (HANDLE_HALF[1] + (edge_z - axis_z0) * np.sin(lean)) / np.cos(lean) - 0.001

    def init_episode(self, sim, variation, rng) -> None:
        sim.set_free_pose("broom/", *self.to_world(sim, (BROOM_X, self.broom_head_y(), HEAD_HALF[2] + 0.0005)))
        for i, (x, y) in enumerate(DIRT_REL):
            sim.set_free_pose(f"dirt{i}/", *self.to_world(sim, (x, y, DIRT_HALF + 0.0005)))

    def success(self, sim) -> bool:
        sensor = f"success_{self.variation_names[self.variation]}"
        return all(sim.overlaps(f"dirt{i}/", sensor) for i in range(len(DIRT_REL)))

    def expert_keyframes(self, sim) -> list[Keyframe]:
        base = sim.body_pose(self.BASE)
        broom_pose = sim.body_pose("broom/")
        rot = quat_to_matrix(broom_pose[1])
        lean = np.radians(LEAN_DEG)
        axis = rot @ np.array([0.0, np.sin(lean), np.cos(lean)])
        start = compose(broom_pose, (np.array([0.0, 0.0, HEAD_HALF[2] - 0.01]), np.array([1.0, 0, 0, 0])))[0]
        # Grasp the handle where it passes above the broom's centre of mass (RLBench: z 0.325 on the handle).
        com = sim.data.xipos[sim.body_id("broom/")]
        lean_dir = np.array([axis[0], axis[1], 0.0]) / np.linalg.norm(axis[:2])
        grasp_pos = start + axis * float((com - start) @ lean_dir / (axis @ lean_dir))
        # Fingers closing along the head's long axis, tool z tilted GRASP_TILT_DEG from vertical toward the
        # holder, so the handle crosses between the pads 26 deg off the tool x axis, clear of the hand.
        tilt = np.radians(GRASP_TILT_DEG)
        approach = rot @ np.array([0.0, np.sin(tilt), -np.cos(tilt)])
        closing = rot[:, 0]
        if np.cross(closing, approach)[2] < 0:  # of the two symmetric grasps, the one with tool x up the handle
            closing = -closing
        grasp_quat = matrix_to_quat(np.column_stack([np.cross(closing, approach), closing, approach]))
        up = np.array([0.0, 0.0, LIFT])
        kfs = [Keyframe(grasp_pos - APPROACH * approach, grasp_quat, 1, 0), Keyframe(grasp_pos, grasp_quat, 0, 0),
               Keyframe(grasp_pos + up, grasp_quat, 0, 1)]
        # The grasp fixes the broom in the TCP frame; the sweep keeps the broom's holder orientation (head level).
        tcp_in_broom = relative_pose(broom_pose, (grasp_pos, grasp_quat))
        y0, y1 = SWEEP_Y[self.variation_names[self.variation]]
        # RLBench wp2-wp4: straight (ignore_collisions) moves; over the start, down behind the dirt, sweep.
        for y, z in ((y0, HOVER), (y0, HEAD_CLEARANCE), (y1, HEAD_CLEARANCE)):
            head = compose(base, (np.array([SWEEP_X, y, HEAD_HALF[2] + z]), np.array([1.0, 0, 0, 0])))
            kfs.append(Keyframe(*tcp_for_tool_pose(head, tcp_in_broom), gripper_open=0, ignore_collisions=1))
        return kfs


TASKS = (SweepToDustpanOfSize,)
