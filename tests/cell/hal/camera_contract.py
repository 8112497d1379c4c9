"""The DepthCamera contract: every DepthCamera implementation must pass these tests.

Subclass ``CameraContract`` and provide ``make_camera`` (a factory returning an unconfigured
DepthCamera looking at something within its range).
"""

from __future__ import annotations

import numpy as np
import pytest

from cell.hal import DepthFrame, LifecycleError, State


class CameraContract:
    @pytest.fixture
    def camera(self, make_camera):
        c = make_camera()
        yield c
        c.close()

    @pytest.fixture
    def active(self, camera):
        camera.configure()
        camera.activate()
        return camera

    def test_inactive_refuses_capture(self, camera):
        camera.configure()
        with pytest.raises(LifecycleError, match="activate"):
            camera.capture()

    def test_frame_has_documented_types_and_shapes(self, active):
        f = active.capture()
        assert isinstance(f, DepthFrame)
        k = f.intrinsics
        assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (k.height, k.width)
        assert f.T_world_camera.shape == (4, 4)
        assert f.points_camera.ndim == 2 and f.points_camera.shape[1] == 3
        valid = np.isfinite(f.depth_m) & (f.depth_m > 0)
        assert len(f.points_camera) == int(valid.sum()) > 0

    def test_points_back_project_to_their_pixels(self, active):
        f = active.capture()
        k = f.intrinsics
        p = f.points_camera
        u = p[:, 0] / p[:, 2] * k.fx + k.cx
        v = p[:, 1] / p[:, 2] * k.fy + k.cy
        ui, vi = np.round(u).astype(int), np.round(v).astype(int)
        np.testing.assert_allclose(u, ui, atol=1e-6)
        np.testing.assert_allclose(f.depth_m[vi, ui], p[:, 2], rtol=1e-6)

    def test_world_points_follow_the_camera_pose(self, active):
        f = active.capture()
        T = f.T_world_camera
        back = (f.points_world - T[:3, 3]) @ T[:3, :3]
        np.testing.assert_allclose(back, f.points_camera, atol=1e-9)

    def test_frames_are_read_only(self, active):
        f = active.capture()
        with pytest.raises(ValueError):
            f.depth_m[0, 0] = 1.0

    def test_close_is_idempotent(self, active):
        active.close()
        active.close()
        assert active.state is State.CLOSED
        with pytest.raises(LifecycleError):
            active.capture()
