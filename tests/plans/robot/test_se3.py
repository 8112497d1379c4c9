"""The rigid-transform helpers, by their properties."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from plans.robot.se3 import rot_x, rot_y, rot_z, rpy


def test_rpy_is_the_urdf_convention():
    rng = np.random.default_rng(3)
    for r, p, y in rng.uniform(-np.pi, np.pi, (20, 3)):
        R = rpy(r, p, y)
        # Fixed axes x, y, z: scipy's extrinsic "xyz"; a proper rotation.
        np.testing.assert_allclose(R, Rotation.from_euler("xyz", [r, p, y]).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0
    np.testing.assert_allclose(rpy(0.3, 0.0, 0.0), rot_x(0.3))
    np.testing.assert_allclose(rpy(0.0, 0.3, 0.0), rot_y(0.3))
    np.testing.assert_allclose(rpy(0.0, 0.0, 0.3), rot_z(0.3))
