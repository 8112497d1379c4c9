"""Joining legs and retraces: at rest at both ends, through the given path, within limits."""

from __future__ import annotations

import numpy as np

from cell.execution.motions import RETRACE_SHARE, join_leg, retrace
from cell.hal.robot import hermite
from plans.motion.limits import MotionLimits


def test_join_leg_goes_from_rest_to_rest_within_limits():
    lim = MotionLimits.iiwa14()
    q0, q1 = np.zeros(7), np.full(7, 0.05)
    traj = join_leg(q0, q1, lim)
    np.testing.assert_allclose(traj.positions_rad[[0, -1]], [q0, q1], atol=1e-9)
    np.testing.assert_allclose(traj.velocities_rad_s[[0, -1]], 0.0)
    _, _, qd = hermite(traj)
    assert np.all(np.abs(qd) <= lim.qd_max * 1.001)
    assert join_leg(q0, q0, lim) is None


def test_retrace_follows_the_path_back_slowly():
    lim = MotionLimits.iiwa14()
    s = np.linspace(0, 1, 400)[:, None]
    path = np.hstack([np.sin(s * 2), s * 0.5, np.zeros((400, 5))])
    traj = retrace(path[::-1], lim)
    np.testing.assert_allclose(traj.positions_rad[0], path[-1], atol=1e-9)
    np.testing.assert_allclose(traj.positions_rad[-1], path[0], atol=1e-9)
    np.testing.assert_allclose(traj.velocities_rad_s[[0, -1]], 0.0)
    _, q, qd = hermite(traj)
    assert np.all(np.abs(qd) <= lim.qd_max * RETRACE_SHARE * 1.05)
    # Every sample lies near the path: it goes back the way it came.
    d = np.min(np.linalg.norm(q[:, None, :] - path[None, :, :], axis=2), axis=1)
    assert d.max() < 0.02


def test_retrace_from_just_after_a_start_from_rest():
    # A motion cut a few knots after it left rest: its knots are crowded (microradians apart
    # next to steps a thousand times longer), the case a spline through them cannot time.
    lim = MotionLimits.iiwa14()
    planned = join_leg(np.zeros(7), np.full(7, 0.5), lim).positions_rad
    rng = np.random.default_rng(0)
    for i in range(1, 12):
        q_now = planned[i] + rng.normal(0.0, 1e-5, 7)
        traj = retrace(np.array([q_now, *planned[: i + 1][::-1]]), lim)
        np.testing.assert_allclose(traj.positions_rad[-1], planned[0], atol=1e-9)
        np.testing.assert_allclose(traj.velocities_rad_s[[0, -1]], 0.0)


def test_retrace_stops_at_a_corner_instead_of_rounding_it():
    lim = MotionLimits.iiwa14()
    s = np.linspace(0.0, 0.2, 50)[:, None]
    e0, e1 = np.eye(7)[0], np.eye(7)[1]
    corner = 0.2 * e0
    path = np.vstack([s * e0, corner + s[1:] * e1])  # along joint 1, then along joint 2
    traj = retrace(path[::-1], lim)
    _, q, qd = hermite(traj)
    # Every sample lies on one of the two legs, and the arm passes the corner at rest.
    off = np.minimum(
        np.linalg.norm(q[:, 1:], axis=1),  # on the first leg: only joint 1 moves
        np.linalg.norm(q[:, [0]] - 0.2, axis=1) + np.linalg.norm(q[:, 2:], axis=1),
    )
    assert off.max() < 1e-4
    at = np.argmin(np.linalg.norm(q - corner, axis=1))
    assert np.linalg.norm(q[at] - corner) < 1e-6 and np.linalg.norm(qd[at]) < 1e-3
