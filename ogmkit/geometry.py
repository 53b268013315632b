"""Small pose helpers: quaternions, SE(3) / SE(2) matrices, relative ego motion.

Quaternions are ``(w, x, y, z)`` as nuScenes stores them.  A pose ``(t, q)`` maps
points of its frame into the parent frame: ``p_parent = R(q) @ p + t``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "rotation_from_quaternion",
    "yaw_from_quaternion",
    "matrix_from_pose",
    "transform_points",
    "rigid_xyz_f32",
    "se2",
    "se2_from_pose",
    "relative_se2",
]


def rotation_from_quaternion(q) -> np.ndarray:
    """3x3 rotation matrix of the unit quaternion ``q = (w, x, y, z)``."""
    w, x, y, z = (float(v) for v in q)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if n == 0:
        raise ValueError("zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_from_quaternion(q) -> float:
    """Heading (rotation about z) of ``q``: the angle of the rotated x axis in the xy plane."""
    r = rotation_from_quaternion(q)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def matrix_from_pose(translation, rotation) -> np.ndarray:
    """4x4 homogeneous ``parent_from_frame`` matrix of a nuScenes pose record."""
    m = np.eye(4)
    m[:3, :3] = rotation_from_quaternion(rotation)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def transform_points(parent_from_frame: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to ``points`` ``(N, >=3)``; extra columns are carried over."""
    p = np.asarray(points)
    out = np.array(p, dtype=np.float64, copy=True)
    m = np.asarray(parent_from_frame, dtype=np.float64)
    out[:, :3] = p[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    return out


def rigid_xyz_f32(parent_from_frame: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(N, 3)`` float32: the first three columns of ``points`` moved by a 4x4 transform.

    Nine column-wise multiply-adds instead of a matrix product: BLAS would copy the strided
    ``points[:, :3]`` first and, with several BLAS threads, wake them all for a 3x3 product; this
    is about 3x faster for a 34k-point sweep. Non-finite rows stay non-finite."""
    R = np.asarray(parent_from_frame[:3, :3], np.float32)
    t = np.asarray(parent_from_frame[:3, 3], np.float32)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    out = np.empty((points.shape[0], 3), np.float32)
    with np.errstate(invalid="ignore"):
        for i in range(3):
            out[:, i] = x * R[i, 0] + y * R[i, 1] + z * R[i, 2] + t[i]
    return out


def se2(x: float, y: float, yaw: float) -> np.ndarray:
    """3x3 homogeneous planar rigid transform."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se2_from_pose(translation, rotation) -> np.ndarray:
    """Planar ``global_from_ego`` of a nuScenes ego pose (x, y and yaw only)."""
    return se2(float(translation[0]), float(translation[1]), yaw_from_quaternion(rotation))


def relative_se2(global_from_prev: np.ndarray, global_from_curr: np.ndarray) -> np.ndarray:
    """``prev_from_curr``: maps current-ego ``(x, y, 1)`` into the previous ego frame."""
    return np.linalg.inv(np.asarray(global_from_prev, dtype=np.float64)) @ np.asarray(
        global_from_curr, dtype=np.float64
    )
