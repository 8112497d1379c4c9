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


@pytest.mark.parametrize("size", [(424, 240), (5, 3)])
def test_backprojection_kernel_equals_the_numpy_reference(size):
    # Same points, same (row-major) order, bit for bit, against the numpy version and the
    # plain masked products; invalid pixels (0, +-inf, NaN, negative) dropped, a subnormal
    # depth kept. An odd width puts a ray with x = 0 on the centre column (0 * inf there).
    from cell.hal.camera import backproject, backproject_numpy

    w, h = size
    k = CameraIntrinsics.from_fov(w, h, 65.0)
    rng = np.random.default_rng(11)
    depth = rng.uniform(0.2, 3.0, (h, w)).astype(np.float32)
    pick = rng.random((h, w))
    depth[pick < 0.05] = 0.0
    depth[(pick >= 0.05) & (pick < 0.08)] = np.inf
    depth[(pick >= 0.08) & (pick < 0.11)] = np.nan
    depth[(pick >= 0.11) & (pick < 0.12)] = -np.inf
    depth[(pick >= 0.12) & (pick < 0.13)] = -0.5
    depth[h // 2, (w - 1) // 2] = np.inf
    depth[0, 0] = np.finfo(np.float32).smallest_subnormal  # > 0: a valid point

    valid = np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(valid)
    z = depth[valid].astype(float)
    plain = np.column_stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z])
    got = backproject(depth, k)
    assert got.dtype == np.float64 and got.shape == plain.shape and got.flags.c_contiguous
    np.testing.assert_array_equal(got, plain)
    np.testing.assert_array_equal(got, backproject_numpy(depth, k))
    np.testing.assert_array_equal(backproject(depth.astype(float), k), plain)
    assert backproject(np.zeros((h, w), np.float32), k).shape == (0, 3)
    with pytest.raises(ValueError, match="shape"):
        backproject(depth.T, k)


def test_importing_the_hal_does_not_load_numba():
    # The back-projection kernel is imported with the first frame: the HAL stays light.
    import subprocess
    import sys

    code = "import sys, cell.hal; assert 'numba' not in sys.modules, 'numba imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
