"""slide_block_to_color_target (RLBench, PerAct fork): push a block onto one of four coloured targets.

Geometry, variations, instructions, success sensors and expert paths follow ``rlbench-tasks.md`` §9 (task-base
'rel' coordinates). The expert closes the gripper at the start pose (RLBench half-closes, ``close_gripper(0.5)``;
our action space has open/closed only) and pushes with the closed fingers along straight lines
(``ignore_collisions``). The gripper yaw keeps the wide side of the closed fingers facing the push direction.
"""

from __future__ import annotations

import numpy as np

from ..props import add_sensor, attach_free, attach_static, box, flat_target
from ..task import Keyframe, Task

BLOCK_HALF = 0.05625 / 2  # RLBench block: 0.05625 m cube, 0.356 kg
BLOCK_MASS = 0.356
BLOCK_REL = (0.025, -0.025)
TARGETS = (  # (colour name, rgb, rel xy): fixed layout, RLBench target1..4
    ("green", (0.0, 0.68, 0.0), (0.025, 0.150)),
    ("blue", (0.0, 0.0, 0.85), (0.225, 0.075)),
    ("pink", (1.0, 0.078, 0.57), (0.025, -0.300)),
    ("yellow", (1.0, 0.76, 0.0), (-0.219, -0.129)),
)
# Push paths per variation: (rel x, rel y) of the TCP from RLBench's point{i}a.. waypoints, plus the push axis the
# closed fingers face at that point (0: x, 1: y in the base frame). The wrist turns only on the "go around" move,
# away from the block; turning while touching it swept it off course (measured).
PATHS = (
    ((0.028, -0.102, 1), (0.028, 0.145, 1)),
    ((-0.072, -0.027, 0), (0.178, -0.027, 0), (0.078, -0.027, 0), (0.221, -0.154, 1), (0.225, 0.070, 1)),
    ((0.022, 0.052, 1), (0.022, -0.295, 1)),
    ((0.078, -0.027, 0), (-0.172, -0.027, 0), (-0.072, -0.027, 0), (-0.215, 0.100, 1), (-0.219, -0.124, 1)),
)
# TCP height while pushing (RLBench 0.027); the hand's underside is 3.7 cm above the TCP and must clear the block's
# top by a few mm (pushing lower, the hand hit the block, measured), so taller blocks are pushed higher.
PUSH_Z = 0.027
HAND_ABOVE_TCP = 0.037
# Block-table friction 0.5 (MuJoCo takes the larger of the two geoms'): a cube pushed at height h tips over when
# mu * h > half its width, and the closed fingers touch it up to its top; with mu = 1 it tipped (measured).
BLOCK_FRICTION = (0.4, 0.005, 0.0001)


class SlideBlockToColorTarget(Task):
    name = "slide_block_to_color_target"
    num_variations = 4
    variation_names = tuple(t[0] for t in TARGETS)
    templates = (
        "slide the block to %s target",
        "slide the block onto the %s square",
        "push the block until it is sitting on top of the %s target",
        "slide the block towards the %s plane",
        "cover the %s target with the block by pushing the block in its direction",
    )
    base_yaw_range = (-np.pi, np.pi)
    block_scale = 1.0  # the generalization variants (slide_block_large/small) change this

    def build(self, arena, base) -> None:
        half = BLOCK_HALF * self.block_scale
        attach_free(arena, box("block", (half, half, half), rgba=(0.75, 0.1, 0.1), mass=BLOCK_MASS,
                                 friction=BLOCK_FRICTION), pos=(0, 0, -1))
        for i, (color, rgb, (x, y)) in enumerate(TARGETS):
            attach_static(base, flat_target(f"{color}_target", (0.05, 0.05), rgb), pos=(x, y, 0.0))
            add_sensor(base, f"success{i + 1}", pos=(x, y, 0.05), half_size=(0.05, 0.05, 0.05))

    def init_episode(self, sim, variation, rng) -> None:
        half = BLOCK_HALF * self.block_scale
        pos, quat = self.to_world(sim, (*BLOCK_REL, half + 0.001))
        sim.set_free_pose("block/", pos, quat)

    def success(self, sim) -> bool:
        return sim.overlaps("block/", f"success{self.variation + 1}")

    def expert_keyframes(self, sim) -> list[Keyframe]:
        path = PATHS[self.variation]
        _, base_quat = sim.body_pose(self.BASE)
        base_yaw = 2.0 * np.arctan2(base_quat[3], base_quat[0])
        keyframes = []
        for k, (x, y, axis) in enumerate(path):
            # tool x along the push axis, so the wide side of the closed fingers (tool y) faces the block
            yaw = base_yaw + (0.0 if axis == 0 else np.pi / 2)
            push_z = max(PUSH_Z, 2 * BLOCK_HALF * self.block_scale + 0.008 - HAND_ABOVE_TCP)
            pos, _ = self.to_world(sim, (x, y, push_z))
            keyframes.append(Keyframe(pos, self.grasp_quat_topdown(yaw), gripper_open=0,
                                      ignore_collisions=int(k > 0)))
        return keyframes


class SlideBlockLarge(SlideBlockToColorTarget):
    """Generalization variant "slide (L)" (paper Table III, evaluation only): the block is 1.25x larger
    (0.0703 m cube, same mass); layout, targets, instructions and expert paths are unchanged."""

    name = "slide_block_large"
    eval_only = True
    block_scale = 1.25


class SlideBlockSmall(SlideBlockToColorTarget):
    """Generalization variant "slide (S)" (paper Table III, evaluation only): the block is 0.75x smaller
    (0.0422 m cube, same mass); layout, targets, instructions and expert paths are unchanged."""

    name = "slide_block_small"
    eval_only = True
    block_scale = 0.75


TASKS = (SlideBlockToColorTarget, SlideBlockLarge, SlideBlockSmall)
