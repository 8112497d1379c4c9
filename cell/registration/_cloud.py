"""Point-cloud helpers shared by the reference and the camera registration (numpy only).

Deterministic by construction: no threads, no hashing whose order could vary between runs.
"""

from __future__ import annotations

import numpy as np


def voxel_downsample(
    points: np.ndarray, voxel_m: float, *attributes: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Average the points (and per-point attributes) falling in each cubic voxel.

    Args:
        points: Points, m, shape (n, 3).
        voxel_m: Voxel edge, m.
        attributes: Arrays of shape (n, k) averaged the same way (normals are renormalised
            by the caller).

    Returns:
        ``(points (m, 3), *attributes (m, k))``, one row per occupied voxel, in the order of
        the voxels' integer coordinates (so the same input always gives the same output).
    """
    points = np.asarray(points, dtype=float)
    if len(points) == 0:
        return (points.reshape(0, 3), *(np.asarray(a, float).reshape(0, a.shape[1])
                                         for a in attributes))  # fmt: skip
    ijk = np.floor(points / voxel_m).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    out = []
    for arr in (points, *attributes):
        arr = np.asarray(arr, dtype=float)
        sums = np.stack(
            [np.bincount(inverse, weights=arr[:, j], minlength=len(counts))
             for j in range(arr.shape[1])], axis=1)  # fmt: skip
        out.append(sums / counts[:, None])
    return tuple(out)


def unit(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` scaled to unit length (zero rows stay zero)."""
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (n, 3) mapped by the 4x4 transform ``T``."""
    return points @ T[:3, :3].T + T[:3, 3]


def yaw_tilt(R: np.ndarray) -> tuple[float, float]:
    """``(yaw about z, tilt of the z axis from vertical)`` of a rotation, rad."""
    yaw = float(np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1]))
    tilt = float(np.arccos(np.clip(R[2, 2], -1.0, 1.0)))
    return yaw, tilt


def rot_z(yaw: float) -> np.ndarray:
    """Rotation about z by ``yaw`` rad, 3x3."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
