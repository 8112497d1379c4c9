"""Shared emulated worlds for the PyBullet fake tests (built once per module: they are slow)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

# The HAL contract suites live with the HAL tests; the PyBullet fakes must pass them too.
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "cell" / "hal"))

from sim.world import World, WorldOptions  # noqa: E402


def yaw_pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = (x, y)
    return T


@pytest.fixture(scope="module")
def world():
    w = World(WorldOptions(ply_contact=False))
    w.add_arm("grasp", yaw_pose(-0.7, 0.55, -40), "gripper")
    yield w
    w.close()
