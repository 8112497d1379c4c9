"""Flange positions of the KUKA LBR iiwa 14 R820, used by the HAL's workspace guard.

Deliberately separate from the planner's robot model: the guard must catch a planning bug,
so it must not share the planner's code. Positions only; no IK, no dynamics.
"""

from __future__ import annotations

import numpy as np

from plans.robot.se3 import rpy

# Joint origins (xyz m, rpy rad) of the iiwa 14 in its base frame, joint axes all local z;
# the same chain as the PyBullet model (kuka_iiwa/model.urdf), which the tests check against.
_HALF_PI = np.pi / 2
_JOINTS = (
    ((0.0, 0.0, 0.1575), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.2025), (_HALF_PI, 0.0, np.pi)),
    ((0.0, 0.2045, 0.0), (_HALF_PI, 0.0, np.pi)),
    ((0.0, 0.0, 0.2155), (_HALF_PI, 0.0, 0.0)),
    ((0.0, 0.1845, 0.0), (-_HALF_PI, np.pi, 0.0)),
    ((0.0, 0.0, 0.2155), (_HALF_PI, 0.0, 0.0)),
    ((0.0, 0.081, 0.0), (-_HALF_PI, np.pi, 0.0)),
)
#: Distance from the joint-7 frame to the media flange along its z axis, m (datasheet).
FLANGE_OFFSET_M = 0.045


_ORIGINS = tuple((np.array(xyz), rpy(*angles)) for xyz, angles in _JOINTS)


def flange_positions(q_rad: np.ndarray) -> np.ndarray:
    """Flange positions in the robot base frame for a batch of joint configurations.

    Args:
        q_rad: Joint positions, rad, shape (n, 7) or (7,).

    Returns:
        Flange origins in the base frame, m, shape (n, 3) (or (3,) for a single configuration).
    """
    q = np.asarray(q_rad, dtype=float)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    n = q.shape[0]
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    p = np.zeros((n, 3))
    for j, (xyz, R_origin) in enumerate(_ORIGINS):
        p = p + R @ xyz
        c, s = np.cos(q[:, j]), np.sin(q[:, j])
        Rz = np.zeros((n, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        R = R @ R_origin @ Rz
    p = p + R[:, :, 2] * FLANGE_OFFSET_M
    return p[0] if single else p


def position_jacobian(q_rad: np.ndarray, step_rad: float = 1e-6) -> np.ndarray:
    """Jacobian of the flange position with respect to the joints, m/rad, shape (3, 7)."""
    q = np.asarray(q_rad, dtype=float).reshape(7)
    batch = np.vstack([q + step_rad * np.eye(7), q - step_rad * np.eye(7)])
    p = flange_positions(batch)
    return ((p[:7] - p[7:]) / (2 * step_rad)).T
