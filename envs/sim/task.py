"""The task API: what a task declares, and nothing about how the simulator runs it.

A task says only what the task is (``house-style.md``): its scene additions, variations and instruction
templates, the placement randomization of its base, a success predicate and a scripted expert that yields
keyframes from privileged simulator state. Randomness always arrives as an argument (a ``numpy`` Generator).

Placement follows RLBench's ``Scene._place_task``: the task base (a static body holding every static and
articulated part and the sensor volumes) gets a uniform xy inside the task's spawn box and a uniform yaw in
``base_yaw_range``; free objects are then placed relative to the base. An attempt is rejected when an expert
keyframe is unreachable (RLBench rejects placements whose waypoints fail IK), up to ``max_placement_attempts``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from dm_control import mjcf

from ..geometry import canonical_grasp, euler_xyz_deg_to_quat, normalize_quaternion, quat_multiply, quat_to_matrix
from .arena import TABLE_HEIGHT
from .scene import Sim


@dataclass
class Keyframe:
    """One keyframe action: a TCP goal pose, the gripper state after it and the path mode."""

    position: np.ndarray  # [3] world
    quaternion: np.ndarray  # [4] wxyz
    gripper_open: int = 1
    ignore_collisions: int = 0

    def __post_init__(self):
        self.position = np.asarray(self.position, dtype=np.float64).reshape(3)
        self.quaternion = normalize_quaternion(np.asarray(self.quaternion, dtype=np.float64).reshape(4))
        self.gripper_open = int(self.gripper_open)
        self.ignore_collisions = int(self.ignore_collisions)


class Task(abc.ABC):
    """Base class of a keyframe task. Subclasses fill the class attributes and the abstract methods."""

    name: ClassVar[str]
    num_variations: ClassVar[int]
    #: instruction templates; ``%s`` (if present) is filled with ``variation_names[v]``
    templates: ClassVar[tuple[str, ...]]
    variation_names: ClassVar[tuple[str, ...] | None] = None
    #: RLBench ``base_rotation_bounds`` (yaw, radians) and the spawn box of the base centre (world xy, metres)
    base_yaw_range: ClassVar[tuple[float, float]] = (-np.pi, np.pi)
    base_xy_range: ClassVar[tuple[tuple[float, float], tuple[float, float]]] = ((0.05, 0.35), (-0.2, 0.2))
    max_placement_attempts: ClassVar[int] = 20
    # geom name prefixes allowed outside the front camera's view (a tall prop's top; every other prop part must be
    # in view, as RLBench's scenes are)
    out_of_view_ok: ClassVar[tuple[str, ...]] = ()
    #: prop model names the optional magic grasp (off by default) may attach (RLBench's registered graspables)
    graspables: ClassVar[tuple[str, ...]] = ()
    #: evaluation-only tasks (the generalization variants) are never used for training
    eval_only: ClassVar[bool] = False

    BASE = "task_base"
    #: the variation of the current episode (set by the env before ``init_episode``)
    variation: int = 0

    # --- scene ---------------------------------------------------------------------------------
    @abc.abstractmethod
    def build(self, arena: mjcf.RootElement, base: mjcf.Element) -> None:
        """Add props to the arena: static/articulated parts and sensors under ``base``, free objects at the root."""

    def static_obstacles(self) -> tuple[str, ...]:
        """Body names (under the base) the collision-aware planner avoids; default: every static part."""
        return ()

    # --- episode -------------------------------------------------------------------------------
    def sample_variation(self, rng: np.random.Generator) -> int:
        return int(rng.integers(self.num_variations))

    def instructions(self, variation: int) -> list[str]:
        """All instruction strings of a variation (RLBench's list; the first is used by default)."""
        self._check_variation(variation)
        if self.variation_names is None:
            return list(self.templates)
        return [t % self.variation_names[variation] if "%s" in t else t for t in self.templates]

    def sample_base_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        (x0, x1), (y0, y1) = self.base_xy_range
        xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        yaw = float(rng.uniform(*self.base_yaw_range))
        return np.array([xy[0], xy[1], TABLE_HEIGHT]), yaw

    @abc.abstractmethod
    def init_episode(self, sim: Sim, variation: int, rng: np.random.Generator) -> None:
        """Set colours, object poses (relative to the already placed base) and joint states for a variation."""

    @abc.abstractmethod
    def success(self, sim: Sim) -> bool:
        """RLBench success conditions of the current variation."""

    @abc.abstractmethod
    def expert_keyframes(self, sim: Sim) -> list[Keyframe]:
        """Scripted expert keyframes computed from privileged state right after ``init_episode``."""

    def replan(self, sim: Sim) -> list[Keyframe] | None:
        """The expert's remaining keyframes from the *current* state (a state-feedback expert), for labelling states
        off the plan of :meth:`expert_keyframes` (DAgger). ``None``: this task's expert cannot plan from an arbitrary
        state (the default; its plan is computed from the initial scene only) or the state is unrecoverable; ``[]``:
        nothing is left to do."""
        return None

    # --- helpers for subclasses ------------------------------------------------------------------
    def _check_variation(self, variation: int) -> None:
        if not 0 <= int(variation) < self.num_variations:
            raise ValueError(f"variation {variation} out of range [0, {self.num_variations}) for task {self.name!r}")

    def to_world(self, sim: Sim, pos_rel, rpy_deg=None, quat_rel=None) -> tuple[np.ndarray, np.ndarray]:
        """A pose given in the task-base frame (RLBench 'rel' coordinates, rpy in degrees) in the world."""
        bpos, bquat = sim.body_pose(self.BASE)
        if quat_rel is None:
            quat_rel = euler_xyz_deg_to_quat(rpy_deg) if rpy_deg is not None else np.array([1.0, 0, 0, 0])
        return sim.compose(bpos, bquat, pos_rel, quat_rel)

    def to_base(self, sim: Sim, pos_world) -> np.ndarray:
        """A world position in the task-base frame (the inverse of :meth:`to_world` for positions)."""
        bpos, bquat = sim.body_pose(self.BASE)
        return (np.asarray(pos_world, dtype=np.float64) - bpos) @ quat_to_matrix(bquat)

    def keyframe(self, sim: Sim, pos_rel, rpy_deg, gripper_open: int = 1, ignore_collisions: int = 0,
                 symmetric: bool = True) -> Keyframe:
        """A keyframe from a base-frame pose; ``symmetric`` canonicalizes the parallel-jaw yaw (see below)."""
        pos, quat = self.to_world(sim, pos_rel, rpy_deg=rpy_deg)
        return Keyframe(pos, canonical_grasp(quat) if symmetric else quat, gripper_open, ignore_collisions)

    @staticmethod
    def grasp_quat_topdown(yaw: float) -> np.ndarray:
        """TCP pointing straight down (tool z = -world z) with tool x at ``yaw`` (canonicalized)."""
        down = np.array([0.0, 1.0, 0.0, 0.0])  # rotation of pi about x: tool z -> -world z
        return canonical_grasp(quat_multiply(np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]), down))
