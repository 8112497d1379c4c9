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


def test_robot_timeout_mid_motion_stops_and_errors(world):
    import numpy as np
    from conftest import yaw_pose
    from robot_contract import cosine_move

    from cell.hal import iiwa14_datasheet_limits
    from drivers.pybullet.robot import PyBulletRobot

    r = PyBulletRobot("timeout_arm", limits=iiwa14_datasheet_limits(),
                      T_world_robot=yaw_pose(0.7, 0.55, -140), world=world)  # fmt: skip
    with r:
        q0 = r.joint_state().positions_rad
        world.inject(flt.DeviceTimeout("timeout_arm", 0.5), at_s=world.time_s + 0.2)
        t0 = world.time_s
        with pytest.raises(DeviceTimeout, match="during a motion"):
            r.execute(cosine_move(q0, np.full(7, 0.2), 1.0))
        assert r.state is State.ERROR
        assert world.time_s - t0 < 0.25  # it stopped when it went silent, not at the end
        q_stop = world.arms["timeout_arm"].joint_state()[0]
        world.run(0.6)
        # The arm held where it stopped; it did not finish the motion on its own.
        assert np.abs(world.arms["timeout_arm"].joint_state()[0] - q_stop).max() < 0.02
        assert np.abs(q_stop - (q0 + 0.2)).max() > 0.05
