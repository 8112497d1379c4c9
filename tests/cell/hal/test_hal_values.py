"""HAL value types: validation on construction, units, and the trajectory interpolation that
the limit checks rely on."""

from __future__ import annotations

import numpy as np
import pytest

from cell.hal import (
    CameraIntrinsics,
    DepthFrame,
    GripperLimits,
    HeaterLimits,
    ImpedanceCommand,
    JointTrajectory,
    RobotLimits,
    iiwa14_datasheet_limits,
)
from cell.hal.robot import hermite


def traj(n=5, T=1.0):
    t = np.linspace(0, T, n)
    q = np.outer(np.sin(t), np.arange(1, 8) * 0.1)
    qd = np.outer(np.cos(t), np.arange(1, 8) * 0.1)
    return JointTrajectory(t, q, qd)


def test_datasheet_limits_in_si():
    lim = iiwa14_datasheet_limits()
    np.testing.assert_allclose(lim.max_speed_rad_s[0], np.radians(85))
    np.testing.assert_allclose(lim.joint_upper_rad[6], np.radians(175))
    np.testing.assert_allclose(lim.joint_lower_rad, -lim.joint_upper_rad)
    assert lim.max_torque_nm[5] == 40.0
    with pytest.raises(ValueError):
        lim.max_speed_rad_s[0] = 100.0  # read-only


@pytest.mark.parametrize(
    "kwargs",
    [
        {"times_s": [0.0]},
        {"times_s": [0.0, 0.0, 1.0]},
        {"times_s": [-0.1, 0.5, 1.0]},
        {"positions_rad": np.zeros((3, 6))},
        {"velocities_rad_s": np.full((3, 7), np.nan)},
        {"efforts_nm": np.zeros((2, 7))},
    ],
)
def test_trajectory_validates(kwargs):
    base = {"times_s": [0.0, 0.5, 1.0], "positions_rad": np.zeros((3, 7)),
            "velocities_rad_s": np.zeros((3, 7))}  # fmt: skip
    base.update(kwargs)
    if len(base["times_s"]) != 3 and "positions_rad" not in kwargs:
        n = len(base["times_s"])
        base["positions_rad"], base["velocities_rad_s"] = np.zeros((n, 7)), np.zeros((n, 7))
    with pytest.raises(ValueError):
        JointTrajectory(**base)


def test_hermite_passes_through_samples_with_their_velocities():
    tr = traj()
    t, q, qd = hermite(tr, substeps=8)
    np.testing.assert_allclose(t[::8], tr.times_s)
    np.testing.assert_allclose(q[::8], tr.positions_rad, atol=1e-12)
    np.testing.assert_allclose(qd[::8], tr.velocities_rad_s, atol=1e-12)


def test_hermite_velocity_is_the_derivative_of_its_position():
    _, q, qd = hermite(traj(), substeps=400)
    t, _, _ = hermite(traj(), substeps=400)
    fd = np.gradient(q, t, axis=0)
    np.testing.assert_allclose(fd[1:-1], qd[1:-1], atol=1e-3)


def test_hermite_is_close_to_the_smooth_curve_it_samples():
    _, q, _ = hermite(traj(n=11), substeps=10)
    t, _, _ = hermite(traj(n=11), substeps=10)
    exact = np.outer(np.sin(t), np.arange(1, 8) * 0.1)
    np.testing.assert_allclose(q, exact, atol=1e-5)


def test_robot_limits_validate():
    lim = iiwa14_datasheet_limits()
    with pytest.raises(ValueError, match="below"):
        RobotLimits(lim.joint_upper_rad, lim.joint_lower_rad, lim.max_speed_rad_s,
                    lim.max_torque_nm, lim.workspace_lower_m, lim.workspace_upper_m)  # fmt: skip
    with pytest.raises(ValueError, match="7 values"):
        RobotLimits(np.zeros(6), np.ones(6), lim.max_speed_rad_s, lim.max_torque_nm,
                    lim.workspace_lower_m, lim.workspace_upper_m)  # fmt: skip


def test_small_value_types_validate():
    with pytest.raises(ValueError):
        ImpedanceCommand([2000.0, -1.0, 2000.0])
    with pytest.raises(ValueError):
        ImpedanceCommand([2000.0] * 3, contact_force_n=-2.0)
    with pytest.raises(ValueError):
        HeaterLimits(60.0, 40.0)
    with pytest.raises(ValueError):
        GripperLimits(max_air_pulse_s=0.0)
    with pytest.raises(ValueError):
        CameraIntrinsics(640, 480, -1.0, 500.0, 320.0, 240.0)


def test_depth_frame_validates():
    k = CameraIntrinsics.from_fov(4, 3, 60.0)
    ok = dict(intrinsics=k, T_world_camera=np.eye(4), points_camera=np.zeros((0, 3)))
    DepthFrame(depth_m=np.zeros((3, 4), np.float32), **ok)
    with pytest.raises(ValueError, match="float32"):
        DepthFrame(depth_m=np.zeros((3, 4)), **ok)
    with pytest.raises(ValueError, match="shape"):
        DepthFrame(depth_m=np.zeros((4, 3), np.float32), **ok)
    bad_pose = dict(ok, T_world_camera=np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection
    with pytest.raises(ValueError, match="rotation"):
        DepthFrame(depth_m=np.zeros((3, 4), np.float32), **bad_pose)
