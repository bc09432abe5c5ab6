"""Shared pieces of the pick-and-place tasks: cylinder sensor volumes, tool orientations from axes, and base
placements that keep a whole scene in bounds and within the Panda's reach.

RLBench's ``place_wine_at_rack_location`` judges success with thin *cylindrical* proximity sensors along the rack
slots; :func:`add_cylinder_sensor` adds such a volume (an invisible MuJoCo cylinder site) and
:func:`overlaps_cylinder` tests it with the same "any part of the object inside the volume" semantics as
:meth:`nsactor.envs.sim.Sim.overlaps` (each geom's oriented bounding box against the volume).

Box-vs-cylinder overlap has no finite set of separating axes, so the test runs alternating projections between
the two convex sets (von Neumann): the iterates converge to a pair of closest points, whose distance is zero
exactly when the sets intersect.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from ..geometry import SCENE_BOUNDS, matrix_to_quat, normalize_quaternion
from .arena import ROBOT_BASE_POS, TABLE_HEIGHT
from .scene import Sim

_PROJECTION_ITERS = 64
_OVERLAP_TOL = 1e-4  # m: closest points nearer than this count as touching


def add_cylinder_sensor(body, name: str, pos: Sequence[float], radius: float, half_length: float,
                        quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0)):
    """An invisible cylinder sensor volume (axis along the site's local z) under ``body`` in its local frame."""
    if radius <= 0 or half_length <= 0:
        raise ValueError(f"cylinder sensor {name!r} needs radius > 0 and half_length > 0, got {radius}, {half_length}")
    return body.add("site", name=name, type="cylinder", pos=pos, quat=quat, size=(radius, half_length),
                    rgba=(0, 1, 0, 0.15), group=5)


def _project_box(p: np.ndarray, center: np.ndarray, rot: np.ndarray, half: np.ndarray) -> np.ndarray:
    return center + rot @ np.clip(rot.T @ (p - center), -half, half)


def _project_cylinder(p: np.ndarray, center: np.ndarray, axis: np.ndarray, radius: float,
                      half_length: float) -> np.ndarray:
    d = p - center
    t = float(d @ axis)
    radial = d - t * axis
    r = float(np.linalg.norm(radial))
    if r > radius:
        radial *= radius / r
    return center + np.clip(t, -half_length, half_length) * axis + radial


def box_cylinder_distance(box, center, axis, radius: float, half_length: float) -> float:
    """Distance between an oriented box ``(center, rotation, half sizes)`` and a solid cylinder (0 if they meet)."""
    bc, br, bh = (np.asarray(x, dtype=np.float64) for x in box)
    center = np.asarray(center, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    p = _project_cylinder(bc, center, axis, radius, half_length)
    q = bc
    for _ in range(_PROJECTION_ITERS):
        q = _project_box(p, bc, br, bh)
        p_next = _project_cylinder(q, center, axis, radius, half_length)
        if np.linalg.norm(p_next - p) < 1e-7:
            p = p_next
            break
        p = p_next
    return float(np.linalg.norm(p - q))


def overlaps_cylinder(sim: Sim, body: str, sensor_site: str) -> bool:
    """RLBench DetectedCondition against a cylinder sensor: any geom of ``body`` overlaps the cylinder."""
    s = sim.site_id(sensor_site)
    if sim.model.site_type[s] != mujoco.mjtGeom.mjGEOM_CYLINDER:
        raise ValueError(f"site {sensor_site!r} is not a cylinder sensor")
    center = sim.data.site_xpos[s].copy()
    axis = sim.data.site_xmat[s].reshape(3, 3)[:, 2].copy()
    radius, half_length = float(sim.model.site_size[s, 0]), float(sim.model.site_size[s, 1])
    return any(box_cylinder_distance(sim._geom_obb(g), center, axis, radius, half_length) < _OVERLAP_TOL
               for g in sim.body_geoms(body))


def tool_quat(z_axis: Sequence[float], y_axis: Sequence[float]) -> np.ndarray:
    """TCP quaternion (wxyz) whose tool z (approach) and tool y (finger closing axis) point along the given
    vectors (``y_axis`` is orthogonalized against ``z_axis``)."""
    z = np.asarray(z_axis, dtype=np.float64)
    z = z / np.linalg.norm(z)
    y = np.asarray(y_axis, dtype=np.float64)
    y = y - (y @ z) * z
    n = np.linalg.norm(y)
    if n < 1e-9:
        raise ValueError(f"y_axis {list(y_axis)} is parallel to z_axis {list(z_axis)}")
    y = y / n
    return normalize_quaternion(matrix_to_quat(np.column_stack([np.cross(y, z), y, z])))


def centered_base_pose(rng: np.random.Generator, center_rel: Sequence[float], center_xy_range,
                       yaw_range: tuple[float, float], accept: Callable[[np.ndarray, float], bool] | None = None,
                       max_draws: int = 2000) -> tuple[np.ndarray, float]:
    """A task-base pose (world position at table height, yaw): the yaw uniform in ``yaw_range``, then the *scene
    centre* (``center_rel``, base frame) uniform in the world box ``center_xy_range``, redrawn until
    ``accept(pos, yaw)`` holds (at most ``max_draws`` times; the last draw is kept).

    RLBench's ``SpawnBoundary`` fits the rotated bounding box of the whole task into the workspace and rejects
    placements whose waypoints the arm cannot reach. Drawing the yaw once keeps it uniform over the whole
    range; only the position is redrawn.
    """
    if max_draws < 1:
        raise ValueError(f"max_draws must be >= 1, got {max_draws}")
    yaw = float(rng.uniform(*yaw_range))
    (x0, x1), (y0, y1) = center_xy_range
    c, s = np.cos(yaw), np.sin(yaw)
    cx, cy = float(center_rel[0]), float(center_rel[1])
    offset = np.array([c * cx - s * cy, s * cx + c * cy])
    for _ in range(max_draws):
        center = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        pos = np.array([*(center - offset), TABLE_HEIGHT])
        if accept is None or accept(pos, yaw):
            break
    return pos, yaw


def world_xy(pos: np.ndarray, yaw: float, points_rel) -> np.ndarray:
    """World xy [N, 2] of base-frame points (xy) for a base at ``pos`` with ``yaw``."""
    p = np.asarray(points_rel, dtype=np.float64).reshape(-1, 2)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.asarray(pos[:2]) + p @ np.array([[c, s], [-s, c]])


def within_reach(points_xy: np.ndarray, r_min: float, r_max: float) -> bool:
    """Every point's horizontal distance from the robot's base lies in ``[r_min, r_max]``."""
    d = np.linalg.norm(np.asarray(points_xy) - np.asarray(ROBOT_BASE_POS[:2]), axis=-1)
    return bool(np.all(d >= r_min) and np.all(d <= r_max))


def within_scene_bounds(points_xy: np.ndarray, margin: float = 0.0) -> bool:
    """Every point lies inside the PerAct scene bounds in xy (shrunk by ``margin``)."""
    b = np.asarray(SCENE_BOUNDS)
    p = np.asarray(points_xy)
    return bool(np.all(p >= b[:2] + margin) and np.all(p <= b[3:5] - margin))
