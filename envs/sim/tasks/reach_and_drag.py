"""reach_and_drag ("drag stick", RLBench, PerAct fork): grasp a stick by one end and drag a cube onto a target.

Layout from ``rlbench-tasks.md`` §2 (task-base 'rel' coordinates): an 8 cm cube at (0.106, -0.150), yaw -80 deg;
a 0.36 m stick lying with its raised end on the cube's top edge and its other end on the table (RLBench pose
(0.145, -0.021, 0.058), rpy (0, -73.5, 70)); the 0.13 m target square at (-0.137, -0.154) with its success
volume (0.10 x 0.10, 1 cm thick, at the table surface); three distractor squares at (0.088, 0.121),
(0.088, -0.379) and (0.253, -0.153). Variation i colours the target ``RLBENCH_COLORS[i]`` and the distractors
``RLBENCH_COLORS[(i + 5, 6, 7) % 20]``. Success: the cube overlaps the success volume (``NothingGrasped`` is not
used by RLBench).

Deviations (our grasp holds by friction only, RLBench's stick is parented to the gripper):
- the stick is 2 cm square instead of 1.28 cm, same length and mass: under the drag load it turns 4 deg in the
  hand instead of 6.7 deg, so its tip stays off the table (measured; both drag the cube onto the target);
- the cube's yaw is -20 deg instead of -80: then the cube's top edge under the stick is square to it, so the stick
  rests at RLBench's pose with vertical sides the pads close flat on (on the oblique edge it rolled 30 deg onto a
  corner, slid for seconds, and then turned 11 deg in the hand when lifted, measured);
- the cube is lighter (0.15 kg instead of 0.512 kg) and slides with friction 0.35 (priority over the table's 0.5):
  dragging RLBench's cube needs 2.5 N at 0.3 m from the grasp, more than the pads' friction resists, and the stick
  turned in the hand (measured);
- the square's model names carry no colour or role (``square_0`` is the target) since colours change per episode
  and the semantic labels must not reveal which square is the goal;
- the expert plans the stick's pose and derives the TCP from the grasp transform (:mod:`nsactor.envs.sim.tools`).
"""

from __future__ import annotations

import numpy as np
from dm_control import mjcf

from ...geometry import quat_multiply, quat_to_matrix
from ..arena import ROBOT_BASE_POS
from ..props import add_sensor, attach_free, attach_static, box, flat_target
from ..task import Keyframe, Task
from ..tools import compose, point_in_frame, sample_layout_pose, tcp_pointing_tool, turn_toward

#: RLBench's colour list (``rlbench/const.py``): (name, rgb); importable by other tasks and tools.
RLBENCH_COLORS = (
    ("red", (1.0, 0.0, 0.0)), ("maroon", (0.5, 0.0, 0.0)), ("lime", (0.0, 1.0, 0.0)), ("green", (0.0, 0.5, 0.0)),
    ("blue", (0.0, 0.0, 1.0)), ("navy", (0.0, 0.0, 0.5)), ("yellow", (1.0, 1.0, 0.0)), ("cyan", (0.0, 1.0, 1.0)),
    ("magenta", (1.0, 0.0, 1.0)), ("silver", (0.75, 0.75, 0.75)), ("gray", (0.5, 0.5, 0.5)),
    ("orange", (1.0, 0.5, 0.0)), ("olive", (0.5, 0.5, 0.0)), ("purple", (0.5, 0.0, 0.5)), ("teal", (0.0, 0.5, 0.5)),
    ("azure", (0.0, 0.5, 1.0)), ("violet", (0.5, 0.0, 1.0)), ("rose", (1.0, 0.0, 0.5)), ("black", (0.0, 0.0, 0.0)),
    ("white", (1.0, 1.0, 1.0)),
)

CUBE_HALF = 0.04
CUBE_REL = (0.106, -0.150)
CUBE_YAW_DEG = -20.0  # RLBench -80 (see the module docstring)
CUBE_MASS = 0.15
CUBE_FRICTION = (0.35, 0.005, 0.0001)
STICK_HALF = (0.01, 0.01, 0.18)  # long axis = local z, as RLBench's cuboid
STICK_MASS = 0.059
STICK_REL = (0.145, -0.021, 0.0615)  # RLBench z 0.058: our thicker stick rests 3.5 mm higher
STICK_RPY = (0.0, -73.5, 70.0)  # RLBench
#: (rel x, rel y) of the squares: the target first, then distractor1..3 (RLBench)
SQUARES = ((-0.137, -0.154), (0.088, 0.121), (0.088, -0.379), (0.253, -0.153))
SQUARE_HALF = 0.065
DISTRACTOR_OFFSETS = (5, 6, 7)
# Expert geometry (rel frame). The stick is grasped 3 cm from its raised end (RLBench 2.7 cm) and lifted 7.6 cm
# (RLBench). Its tip goes down beyond the cube's +x face at x = DRAG_X (RLBench 0.177), the stick tilted
# DRAG_TILT_DEG below horizontal and rising toward -y over the cube (RLBench ~49 deg, which pushes the tip into the
# table). TIP_HEIGHT is the planned height of the tip's axis point: the stick sags in the friction grasp, 2 deg
# once lifted and 4 deg by the end of the drag, which keeps its lowest corner 1-2 cm above the table (measured;
# planned lower, the tip rubbed the table). The drag then moves the cube's centre onto the target's x.
GRASP_FROM_END = 0.03
LIFT = 0.076
DRAG_X = 0.177
TIP_Y = -0.10
TIP_HEIGHT = 0.035
DRAG_TILT_DEG = 40.0


def cube(name: str, rgba) -> mjcf.RootElement:
    prop = box(name, (CUBE_HALF,) * 3, rgba=rgba, mass=CUBE_MASS, friction=CUBE_FRICTION)
    prop.find("geom", name).priority = 1  # its friction, not the table's larger one, governs the slide
    return prop


class ReachAndDrag(Task):
    name = "reach_and_drag"
    num_variations = len(RLBENCH_COLORS)
    variation_names = tuple(c[0] for c in RLBENCH_COLORS)
    templates = (
        "use the stick to drag the cube onto the %s target",
        "pick up the stick and use it to push or pull the cube onto the %s target",
        "drag the block towards the %s square on the table top",
        "grasping the stick by one end, pick it up and use the its other end to move the block onto the %s target",
    )
    base_yaw_range = (-np.pi, np.pi)
    graspables = ("stick",)
    # The layout (squares included) spans about 0.33 m around LAYOUT_CENTER; its centre is kept inside a box that
    # keeps it within the PerAct bounds for every yaw, biased away from the robot. Placements whose drag ends
    # within 0.3 m of the robot's base are redrawn (there the elbow reached its limit, measured).
    LAYOUT_CENTER = (0.06, -0.13)
    CENTER_BOX = ((0.10, 0.37), (-0.17, 0.17))
    DRAG_END_REL = (-0.085, -0.353)

    def build(self, arena, base) -> None:
        attach_free(arena, cube("cube", (0.75, 0.1, 0.1)), pos=(0, 0, -1))
        attach_free(arena, box("stick", STICK_HALF, rgba=(0.45, 0.3, 0.15), mass=STICK_MASS), pos=(0, 0, -2))
        for i, (x, y) in enumerate(SQUARES):
            attach_static(base, flat_target(f"square_{i}", (SQUARE_HALF, SQUARE_HALF), (0.5, 0.5, 0.5)),
                          pos=(x, y, 0.0))
        add_sensor(base, "success0", pos=(*SQUARES[0], 0.0), half_size=(0.05, 0.05, 0.005))
        self.build_extra(arena, base)

    def build_extra(self, arena, base) -> None:
        """Hook for the generalization variant."""

    def sample_base_pose(self, rng):
        return sample_layout_pose(rng, self.base_yaw_range, self.LAYOUT_CENTER, self.CENTER_BOX,
                                  keep_away=((self.DRAG_END_REL, ROBOT_BASE_POS[:2], 0.3),))

    def colors(self, variation: int) -> list[tuple[float, float, float]]:
        n = len(RLBENCH_COLORS)
        return [RLBENCH_COLORS[variation][1]] + [RLBENCH_COLORS[(variation + k) % n][1] for k in DISTRACTOR_OFFSETS]

    def init_episode(self, sim, variation, rng) -> None:
        for i, rgb in enumerate(self.colors(variation)):
            sim.set_geom_rgba(f"square_{i}/", rgb)
        sim.set_free_pose("cube/", *self.to_world(sim, (*CUBE_REL, CUBE_HALF + 0.0005), rpy_deg=(0, 0, CUBE_YAW_DEG)))
        sim.set_free_pose("stick/", *self.to_world(sim, STICK_REL, rpy_deg=STICK_RPY))

    def success(self, sim) -> bool:
        return sim.overlaps("cube/", "success0")

    def expert_keyframes(self, sim) -> list[Keyframe]:
        base = sim.body_pose(self.BASE)
        rbase = quat_to_matrix(base[1])
        stick = sim.body_pose("stick/")
        axis = quat_to_matrix(stick[1])[:, 2]  # toward the raised end (local +z)
        # RLBench wp0-wp2: straight down onto the raised end, tool x along the stick, fingers across it; lift.
        grasp = (stick[0] + axis * (STICK_HALF[2] - GRASP_FROM_END),
                 self.grasp_quat_topdown(float(np.arctan2(axis[1], axis[0]))))
        up = np.array([0.0, 0.0, LIFT])
        kfs = [Keyframe(grasp[0] + up, grasp[1], 1, 0), Keyframe(grasp[0], grasp[1], 0, 0),
               Keyframe(grasp[0] + up, grasp[1], 0, 1)]
        # The grasp fixes the stick in the TCP frame; plan where its tip goes and derive the TCP (tools.py).
        tip_tcp = point_in_frame(grasp, stick[0] - axis * STICK_HALF[2])
        # RLBench wp4: the stick in the vertical plane x = DRAG_X, tip down beyond the cube, fingers closing along x.
        tilt = np.radians(DRAG_TILT_DEG)
        tip_w = compose(base, (np.array([DRAG_X, TIP_Y, TIP_HEIGHT]), base[1]))[0]
        pos, quat = tcp_pointing_tool(tip_tcp, tip_w, rbase @ np.array([0.0, np.cos(tilt), -np.sin(tilt)]),
                                      rbase[:, 0])
        # RLBench wp3: the same TCP position turned about the closing axis until the tool points straight down
        # (the stick at its grasp tilt, tip above the cube); wp4 then swings the tip down beyond the cube's far side.
        rot = quat_to_matrix(quat)
        level = quat_multiply(turn_toward(rot[:, 1], rot[:, 2], (0.0, 0.0, -1.0)), quat)
        # RLBench wp5: drag toward -x until the cube's centre (pushed by the stick's face) is over the target.
        drag = rbase @ np.array([SQUARES[0][0] + CUBE_HALF + STICK_HALF[0] - DRAG_X, 0.0, 0.0])
        return kfs + [Keyframe(pos, level, 0, 0), Keyframe(pos, quat, 0, 1), Keyframe(pos + drag, quat, 0, 1)]


class ReachAndDragDistractor(ReachAndDrag):
    """Generalization variant "drag (D)" (evaluation only): reach_and_drag with a second cube on the table.

    The extra cube ``cube_1`` (the same 8 cm size, mass and friction as the cube to drag, but blue-grey; its
    semantic label is "cube" too) stands at rel (-0.08, 0.10), yaw 25 deg, on the bare table 25 cm to the target's
    +y side: off every square, the stick, the drag path and the arm's moves, so the expert's plan is the one of
    reach_and_drag (the test checks the expert leaves it in place). Squares, colours, instructions and success are
    unchanged: the policy must pick the cube under the stick and leave the second cube alone.
    """

    name = "reach_and_drag_distractor"
    eval_only = True
    SECOND_CUBE_REL = (-0.08, 0.10)

    def build_extra(self, arena, base) -> None:
        attach_free(arena, cube("cube_1", (0.3, 0.4, 0.6)), pos=(0, 0, -3))

    def init_episode(self, sim, variation, rng) -> None:
        super().init_episode(sim, variation, rng)
        sim.set_free_pose("cube_1/", *self.to_world(sim, (*self.SECOND_CUBE_REL, CUBE_HALF + 0.0005),
                                                    rpy_deg=(0, 0, 25.0)))


TASKS = (ReachAndDrag, ReachAndDragDistractor)
