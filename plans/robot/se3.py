"""Small rigid-transform helpers (4x4 homogeneous matrices, SO(3) log) used by the robot package.

Pure numpy on single transforms or stacks ``(..., 4, 4)``; no robot knowledge lives here.
"""

from __future__ import annotations

import math

import numpy as np


def make_transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Return the 4x4 transform with rotation ``R`` (3, 3) and translation ``p`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def translation(x: float, y: float, z: float) -> np.ndarray:
    """Return a pure translation transform (m)."""
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def rot_x(angle: float) -> np.ndarray:
    """Return the 3x3 rotation about x by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Return the 3x3 rotation about y by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """Return the 3x3 rotation about z by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Return the 3x3 rotation of roll-pitch-yaw angles (rad).

    ``rot_z(yaw) rot_y(pitch) rot_x(roll)``: the URDF and ROS convention (fixed axes x, y, z).
    """
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def invert(T: np.ndarray) -> np.ndarray:
    """Invert a rigid transform or a stack of them ``(..., 4, 4)`` without a general inverse."""
    R = T[..., :3, :3]
    p = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, p)
    out[..., 3, 3] = 1.0
    return out


def skew(v: np.ndarray) -> np.ndarray:
    """Return the 3x3 cross-product matrix of ``v`` (3,), so ``skew(a) @ b == a x b``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def log3(R: np.ndarray) -> np.ndarray:
    """Return the rotation vector (rad, (3,)) of a rotation matrix, robust near 0 and pi."""
    cos_theta = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes; the axis comes from the symmetric part.
        B = 0.5 * (R + np.eye(3))
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / np.sqrt(max(B[k, k], 1e-300))
        if axis @ w < 0.0:
            axis = -axis
        return theta * axis / np.linalg.norm(axis)
    return theta / (2.0 * np.sin(theta)) * w


def log3_batch(R: np.ndarray) -> np.ndarray:
    """:func:`log3` of a stack of rotation matrices (n, 3, 3): rotation vectors (n, 3)."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    cos_theta = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) * 0.5, -1.0, 1.0)
    theta = np.arccos(cos_theta)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    out = np.where(small[:, None], 0.5 * w, (theta / (2.0 * sin))[:, None] * w)
    for i in np.nonzero(np.pi - theta < 1e-4)[0]:
        out[i] = log3(R[i])
    return out


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the angle (rad) between vectors along the last axis, accurate at 0 and pi."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.ndim == 1 and b.ndim == 1:  # the hot path in IK: plain floats beat array calls
        ax, ay, az = a.tolist()
        bx, by, bz = b.tolist()
        cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), ax * bx + ay * by + az * bz)
    c = np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )
    # atan2 of |a x b| and a.b stays accurate where arccos of the dot product does not.
    return np.arctan2(np.sqrt(np.sum(c * c, axis=-1)), np.sum(a * b, axis=-1))
