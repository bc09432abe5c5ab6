"""Helpers for tasks where the robot uses a held tool (a stick, a broom), and their large layouts' placement.

A tool is held by friction only, so an expert cannot command the tool directly: it plans the *tool* pose it wants
(the stick's tip behind a cube, the broom head behind the dirt), and the TCP pose follows from the fixed transform
between the TCP and the tool that the grasp creates. That transform is known before the grasp happens because the
expert chooses the grasp pose from the tool's privileged pose (:func:`relative_pose`), and a friction grasp that
closes symmetrically around a handle barely moves it (measured on the two tool tasks, see their docstrings).
"""

from __future__ import annotations

import numpy as np

from ..geometry import matrix_to_quat, quat_multiply, quat_to_matrix
from .arena import TABLE_HEIGHT

Pose = tuple[np.ndarray, np.ndarray]  # (position [3], quaternion wxyz [4])


def pose_inverse(pos, quat) -> Pose:
    """Inverse of a rigid transform given as (position, wxyz quaternion)."""
    q = np.asarray(quat, dtype=np.float64)
    q_inv = np.array([q[0], -q[1], -q[2], -q[3]]) / float(q @ q)
    return -(quat_to_matrix(q_inv) @ np.asarray(pos, dtype=np.float64)), q_inv


def compose(a: Pose, b: Pose) -> Pose:
    """``a * b``: the pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame."""
    return np.asarray(a[0]) + quat_to_matrix(a[1]) @ np.asarray(b[0], dtype=np.float64), quat_multiply(a[1], b[1])


def relative_pose(frame: Pose, child: Pose) -> Pose:
    """Pose of ``child`` in ``frame`` (both given in the same parent frame): ``frame^-1 * child``."""
    return compose(pose_inverse(*frame), child)


def align_axes(a_local, a_world, b_local, b_world) -> np.ndarray:
    """Rotation (wxyz) mapping direction ``a_local`` exactly onto ``a_world`` and ``b_local`` as close as possible
    onto ``b_world`` (the components of ``b`` orthogonal to ``a`` are aligned). Raises if ``b`` is parallel to ``a``.
    """

    def frame(a, b):
        a = np.asarray(a, dtype=np.float64)
        a = a / np.linalg.norm(a)
        b = np.asarray(b, dtype=np.float64) - a * (a @ np.asarray(b, dtype=np.float64))
        n = np.linalg.norm(b)
        if n < 1e-6:
            raise ValueError(f"align_axes: secondary direction {b} is parallel to the primary one {a}")
        b = b / n
        return np.stack([a, b, np.cross(a, b)], axis=1)

    return matrix_to_quat(frame(a_world, b_world) @ frame(a_local, b_local).T)


def point_in_frame(frame: Pose, point) -> np.ndarray:
    """Coordinates of a point (given in the parent frame) in ``frame``."""
    return quat_to_matrix(frame[1]).T @ (np.asarray(point, dtype=np.float64) - np.asarray(frame[0]))


def tcp_for_tool_pose(tool_world: Pose, tcp_in_tool: Pose) -> Pose:
    """TCP pose that puts a held tool at ``tool_world``, given the grasp transform ``tcp_in_tool``."""
    return compose(tool_world, tcp_in_tool)


def tcp_pointing_tool(point_tcp, point_world, dir_world, closing_world) -> Pose:
    """TCP pose that puts a held tool's point (``point_tcp``, in the TCP frame, e.g. a stick's tip) at
    ``point_world``, with the TCP-to-point direction along ``dir_world`` and the fingers closing along
    ``closing_world``; of the closing axis' two signs, the one that points the tool (TCP z) most downward."""
    point_tcp = np.asarray(point_tcp, dtype=np.float64)
    best = None
    for sign in (1.0, -1.0):
        quat = align_axes(point_tcp, dir_world, (0.0, 1.0, 0.0), sign * np.asarray(closing_world, dtype=np.float64))
        if best is None or quat_to_matrix(quat)[2, 2] < quat_to_matrix(best)[2, 2]:
            best = quat
    return np.asarray(point_world, dtype=np.float64) - quat_to_matrix(best) @ point_tcp, best


def axis_angle_quat(axis, angle: float) -> np.ndarray:
    """Quaternion (wxyz) of a rotation by ``angle`` radians about ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return np.concatenate([[np.cos(angle / 2.0)], np.sin(angle / 2.0) * a])


def turn_toward(axis, current, wanted) -> np.ndarray:
    """Rotation (wxyz) about ``axis`` that brings direction ``current`` closest to ``wanted``."""
    n = np.asarray(axis, dtype=np.float64)
    n = n / np.linalg.norm(n)

    def project(v):
        v = np.asarray(v, dtype=np.float64)
        v = v - n * (n @ v)
        return v / np.linalg.norm(v)

    c, w = project(current), project(wanted)
    return axis_angle_quat(n, float(np.arctan2(n @ np.cross(c, w), c @ w)))


def sample_layout_pose(rng: np.random.Generator, yaw_range: tuple[float, float], center_rel, center_box,
                       keep_away: tuple = (), max_draws: int = 100) -> tuple[np.ndarray, float]:
    """A task-base pose (table height, yaw) for a layout too large for a fixed spawn box around the base origin.

    The yaw is uniform in ``yaw_range`` and the layout centre (``center_rel``, base frame) uniform in the world box
    ``center_box``, so the rotated layout stays where the box allows (RLBench's ``SpawnBoundary`` fits the rotated
    bounding box). Draws where a base-frame point of ``keep_away`` ((rel xy, world xy, min distance) triples) comes
    closer than its distance to its world point are redrawn, yaw included, as RLBench redraws placements that
    collide with the arm or leave a waypoint unreachable; after ``max_draws`` the last draw is kept.
    """
    (x0, x1), (y0, y1) = center_box
    for _ in range(max_draws):
        yaw = float(rng.uniform(*yaw_range))
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)]) - rot @ np.asarray(center_rel, dtype=np.float64)
        if all(np.linalg.norm(xy + rot @ np.asarray(rel) - np.asarray(world)) >= dist
               for rel, world, dist in keep_away):
            break
    return np.array([xy[0], xy[1], TABLE_HEIGHT]), yaw
