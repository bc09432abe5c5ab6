"""Articulated props (hinged doors and handles, sliding drawers) and expert helpers for manipulating them.

An articulated prop is its own ``mjcf.RootElement`` holding one moving body on one hinge or slide joint, built
from primitive geoms like :func:`nsactor.envs.sim.props.compound`. Attach it under the task base with
:func:`nsactor.envs.sim.props.attach_static` at the joint's position: the joint sits at the prop's origin, so the
mount pose is the hinge (or the closed drawer's) pose in the task-base frame. Full MJCF names then read
``<model>/<joint>`` (:func:`joint_name`) and ``<model>/link`` (the moving body).

Every joint carries resistance (``frictionloss``: a part stays where it is left, like RLBench's locked motors
with a small maximum torque), viscous damping, armature (the reflected inertia that keeps light parts stable
under 2 ms steps) and limits. The expert helpers turn a grasp about a joint axis (taps) and lay straight chords
along a door's arc (our keyframes are straight Cartesian moves, RLBench's door path is a curve).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from dm_control import mjcf

from ..geometry import quat_multiply
from .props import add_parts

MOVING_BODY = "link"


@dataclass(frozen=True)
class JointDynamics:
    """Passive dynamics of a prop joint (SI units: N m or N of friction, N m s/rad or N s/m of damping)."""

    frictionloss: float
    damping: float
    armature: float
    range: tuple[float, float]

    def __post_init__(self):
        if self.frictionloss < 0 or self.damping < 0 or self.armature < 0:
            raise ValueError(f"frictionloss, damping and armature must be >= 0, got {self}")
        if not self.range[0] < self.range[1]:
            raise ValueError(f"joint range must be increasing, got {self.range}")


def _articulated(name: str, joint_type: str, axis: Sequence[float], parts: Sequence[dict], dynamics: JointDynamics,
                 joint: str, semantic: str | None) -> mjcf.RootElement:
    root = mjcf.RootElement(model=name)
    body = root.worldbody.add("body", name=MOVING_BODY)
    body.add("joint", name=joint, type=joint_type, axis=axis, range=dynamics.range, limited=True,
             frictionloss=dynamics.frictionloss, damping=dynamics.damping, armature=dynamics.armature)
    add_parts(body, parts, semantic or name)
    return root


def hinged(name: str, parts: Sequence[dict], dynamics: JointDynamics, axis: Sequence[float] = (0.0, 0.0, 1.0),
           joint: str = "hinge", semantic: str | None = None) -> mjcf.RootElement:
    """A body on a hinge through the prop origin (a door, a tap handle); ``parts`` are in the hinge frame."""
    return _articulated(name, "hinge", axis, parts, dynamics, joint, semantic)


def sliding(name: str, parts: Sequence[dict], dynamics: JointDynamics, axis: Sequence[float] = (0.0, 1.0, 0.0),
            joint: str = "slide", semantic: str | None = None) -> mjcf.RootElement:
    """A body on a slide joint (a drawer); ``parts`` are in the closed pose's frame, ``q = 0`` is closed."""
    return _articulated(name, "slide", axis, parts, dynamics, joint, semantic)


def moving_body(prop: mjcf.RootElement) -> mjcf.Element:
    """The moving body of an articulated prop (to add sensors that move with it, e.g. a drawer's inner volume)."""
    return prop.find("body", MOVING_BODY)


def joint_name(model: str, joint: str) -> str:
    """Full MJCF name of a prop joint once attached (``<model>/<joint>``)."""
    return f"{model}/{joint}"


# --- expert helpers -------------------------------------------------------------------------------
def yaw_about_z(quat_wxyz, angle: float) -> np.ndarray:
    """An orientation turned by ``angle`` (rad) about the world (or task-base) z axis."""
    return quat_multiply(np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)]), np.asarray(quat_wxyz))


def arc_points(hinge_xy: Sequence[float], point_xy: Sequence[float], angles: Sequence[float]) -> np.ndarray:
    """``[N, 2]``: ``point_xy`` turned about a vertical hinge at ``hinge_xy`` by each angle (rad), in that plane.

    Straight chords between consecutive points run inside the circle by the sagitta ``r (1 - cos(d / 2))`` at
    their middle (``d`` the angle between the points); a grasped handle must absorb it.
    """
    h = np.asarray(hinge_xy, dtype=np.float64)
    r = np.asarray(point_xy, dtype=np.float64) - h
    a = np.asarray(angles, dtype=np.float64).reshape(-1, 1)
    return h + np.concatenate([np.cos(a) * r[0] - np.sin(a) * r[1], np.sin(a) * r[0] + np.cos(a) * r[1]], axis=1)
