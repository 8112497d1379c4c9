"""Faults seen through the HAL: a silenced device raises DeviceTimeout and enters ERROR."""

from __future__ import annotations

import pytest

from cell.hal import DeviceFault, DeviceTimeout, State
from cell.hal.camera import CameraIntrinsics
from drivers.pybullet.camera import PyBulletCamera
from drivers.pybullet.heater import PyBulletHeater
from sim import faults as flt


def test_device_timeout_raises_through_the_hal(world):
    h = PyBulletHeater("timeout_heater", world=world)
    with h:
        world.inject(flt.DeviceTimeout("timeout_heater", 0.05))
        with pytest.raises(DeviceTimeout):
            h.temperature_c()
        assert h.state is State.ERROR
        world.run(0.06)
        h.recover()
        assert h.temperature_c() > 0


def test_camera_dropout_fail_is_a_device_fault(world):
    import numpy as np

    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = 1.4
    cam = PyBulletCamera("drop_cam", intrinsics=CameraIntrinsics.from_fov(640, 480, 65.0),
                         T_world_camera=T, world=world)  # fmt: skip
    with cam:
        world.inject(flt.CameraDropout("drop_cam", 0.05, "fail"))
        with pytest.raises(DeviceFault, match="dropout"):
            cam.capture()
        world.run(0.06)
        world.inject(flt.CameraDropout("drop_cam", 0.05, "empty"))
        assert len(cam.capture().points_camera) == 0
