"""Reusable expert keyframe sequences (grasp, lift, place, release) in the task-base frame.

Task experts are short lists of RLBench-style waypoints; these helpers keep the recurring patterns in one place.
Every pose is given in the task-base frame (RLBench 'rel' coordinates, rpy in degrees, extrinsic xyz).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .scene import Sim
from .task import Keyframe, Task

Vec3 = Sequence[float]


def grasp_sequence(task: Task, sim: Sim, grasp_rel: Vec3, rpy: Vec3, approach: float = 0.075, lift: float = 0.075,
                   approach_collision_aware: bool = True) -> list[Keyframe]:
    """Pre-grasp above (open) -> descend and close -> lift straight up (closed, ``ignore_collisions``).

    ``approach``/``lift`` are heights above the grasp point along the base z axis.
    """
    g = np.asarray(grasp_rel, dtype=np.float64)
    up = np.array([0.0, 0.0, 1.0])
    return [
        task.keyframe(sim, g + approach * up, rpy, gripper_open=1, ignore_collisions=int(not approach_collision_aware)),
        task.keyframe(sim, g, rpy, gripper_open=0, ignore_collisions=0),
        task.keyframe(sim, g + lift * up, rpy, gripper_open=0, ignore_collisions=1),
    ]


def place_sequence(task: Task, sim: Sim, place_rel: Vec3, rpy: Vec3, approach: float = 0.05) -> list[Keyframe]:
    """Move above the place point (closed, collision-aware) -> lower and release (``ignore_collisions``)."""
    p = np.asarray(place_rel, dtype=np.float64)
    return [
        task.keyframe(sim, p + np.array([0.0, 0.0, approach]), rpy, gripper_open=0, ignore_collisions=0),
        task.keyframe(sim, p, rpy, gripper_open=1, ignore_collisions=1),
    ]
