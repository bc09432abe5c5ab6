"""Pose and discretization helpers shared by the simulator, the datasets and the agents.

Quaternions are wxyz (see :mod:`nsactor.envs.keys`). The discretizations follow PerAct exactly:

- translation: ``index = floor((p - bounds_min) / voxel_size)`` clipped to ``[0, D-1]``; the inverse
  returns the voxel centre (PerAct ``utils.point_to_voxel_index``).
- rotation: quaternion flipped to ``w >= 0``, scipy extrinsic ``'xyz'`` Euler angles in degrees, ``+180``,
  ``round(/resolution)``, with bin ``360/resolution`` wrapped to 0 (PerAct ``quaternion_to_discrete_euler``).
  The inverse is ``bin * resolution - 180`` degrees (PerAct ``discrete_euler_to_quaternion``).

All functions broadcast over leading dimensions and accept numpy arrays (torch tensors are converted).
"""

from __future__ import annotations

import warnings

import numpy as np

# The bounds and the rotation discretization are defined once in a leaf module the model side imports too.
from nsactor.modules.conventions import NUM_ROTATION_BINS, ROTATION_RESOLUTION_DEG, SCENE_BOUNDS  # noqa: F401
from scipy.spatial.transform import Rotation


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def wxyz_to_xyzw(q) -> np.ndarray:
    q = _np(q)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def xyzw_to_wxyz(q) -> np.ndarray:
    q = _np(q)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def normalize_quaternion(q) -> np.ndarray:
    """Unit quaternion with a non-negative w (the canonical one of the +-q pair)."""
    q = _np(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_matrix(q_wxyz) -> np.ndarray:
    return Rotation.from_quat(wxyz_to_xyzw(q_wxyz).reshape(-1, 4)).as_matrix().reshape(*_np(q_wxyz).shape[:-1], 3, 3)


def matrix_to_quat(mat) -> np.ndarray:
    mat = _np(mat)
    q = Rotation.from_matrix(mat.reshape(-1, 3, 3)).as_quat().reshape(*mat.shape[:-2], 4)
    return normalize_quaternion(xyzw_to_wxyz(q))


def quat_multiply(a_wxyz, b_wxyz) -> np.ndarray:
    """Hamilton product a * b (apply b first, then a)."""
    a, b = _np(a_wxyz), _np(b_wxyz)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def tool_x_world_x(q_wxyz) -> np.ndarray:
    """World-x component of the tool x axis of orientations ``[..., 4]`` (wxyz): ``canonical_grasp`` keeps it >= 0."""
    return quat_to_matrix(q_wxyz)[..., 0, 0]


def canonical_grasp(q_wxyz) -> np.ndarray:
    """Of the two gripper orientations that differ by pi about the tool axis (the same parallel-jaw grasp),
    pick the one whose tool x axis points away from the robot (world x > 0 side), i.e. the one closer to the home
    orientation. Experts use it so that the wrist never turns half a circle for a symmetric grasp (and the
    rotation labels stay in one half of the yaw range); the SE(3) augmentation uses it to keep turned labels so."""
    q = _np(q_wxyz)
    return normalize_quaternion(np.where(tool_x_world_x(q)[..., None] < 0.0, grasp_twin(q), q))


def grasp_twin(q_wxyz) -> np.ndarray:
    """The other parallel-jaw orientation of the same grasp: ``q`` turned pi about its tool z axis."""
    return quat_multiply(_np(q_wxyz), np.array([0.0, 0.0, 0.0, 1.0]))


def quat_angle_deg(a_wxyz, b_wxyz) -> np.ndarray:
    """Geodesic angle between two orientations, degrees in [0, 180]."""
    a = normalize_quaternion(a_wxyz)
    b = normalize_quaternion(b_wxyz)
    dot = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(dot))


def euler_xyz_deg_to_quat(euler_deg) -> np.ndarray:
    e = _np(euler_deg)
    q = Rotation.from_euler("xyz", e.reshape(-1, 3), degrees=True).as_quat().reshape(*e.shape[:-1], 4)
    return normalize_quaternion(xyzw_to_wxyz(q))


def quat_to_euler_xyz_deg(q_wxyz) -> np.ndarray:
    q = normalize_quaternion(q_wxyz)
    with warnings.catch_warnings():
        # At +-90 deg pitch scipy sets the third angle to zero, a valid (PerAct-identical) choice; not worth a warning.
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        e = Rotation.from_quat(wxyz_to_xyzw(q).reshape(-1, 4)).as_euler("xyz", degrees=True)
    return e.reshape(*q.shape[:-1], 3)


def quat_to_discrete_euler(q_wxyz, resolution: int = ROTATION_RESOLUTION_DEG) -> np.ndarray:
    """PerAct's rotation label: int64 bins in ``[0, 360/resolution)`` per extrinsic xyz axis."""
    euler = quat_to_euler_xyz_deg(q_wxyz) + 180.0
    bins = np.around(euler / resolution).astype(np.int64)
    bins[bins == int(360 // resolution)] = 0
    return bins


def discrete_euler_to_quat(bins, resolution: int = ROTATION_RESOLUTION_DEG) -> np.ndarray:
    """Inverse of :func:`quat_to_discrete_euler` (bin centres)."""
    b = np.asarray(bins.detach().cpu().numpy() if hasattr(bins, "detach") else bins, dtype=np.float64)
    return euler_xyz_deg_to_quat(b * resolution - 180.0)


def voxel_size(bounds=SCENE_BOUNDS, grid_size: int = 100) -> np.ndarray:
    b = _np(bounds)
    return (b[3:] - b[:3]) / grid_size


def point_to_voxel_index(points, bounds=SCENE_BOUNDS, grid_size: int = 100) -> np.ndarray:
    """World points ``[..., 3]`` to int64 voxel indices ``[..., 3]`` (PerAct convention, clipped)."""
    p = _np(points)
    b = _np(bounds)
    res = (b[3:] - b[:3]) / grid_size
    idx = np.floor((p - b[:3]) / (res + 1e-12)).astype(np.int64)
    return np.clip(idx, 0, grid_size - 1)


def voxel_index_to_point(index, bounds=SCENE_BOUNDS, grid_size: int = 100) -> np.ndarray:
    """Voxel indices ``[..., 3]`` to the world position of the voxel centre."""
    i = _np(index)
    b = _np(bounds)
    res = (b[3:] - b[:3]) / grid_size
    return b[:3] + (i + 0.5) * res


def in_bounds(points, bounds=SCENE_BOUNDS) -> np.ndarray:
    p = _np(points)
    b = _np(bounds)
    return np.all((p >= b[:3]) & (p <= b[3:]), axis=-1)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 camera-to-world matrix in OpenCV axes (x right, y down, z forward) looking from eye at target."""
    eye, target, up = _np(eye), _np(target), _np(up)
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:  # looking straight along `up`
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    mat = np.eye(4)
    mat[:3, 0], mat[:3, 1], mat[:3, 2], mat[:3, 3] = x, y, z, eye
    return mat
