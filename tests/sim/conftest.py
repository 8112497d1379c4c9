"""Helpers for the emulator tests."""

from __future__ import annotations

import numpy as np


def yaw_pose(x: float, y: float, yaw_deg: float, z: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T
