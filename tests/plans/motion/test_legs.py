import numpy as np

from plans.motion.legs import LEG_JERK_SHARE, dwell, leg
from plans.motion.limits import MotionLimits

LIM = MotionLimits.iiwa14()
Q0 = np.array([0.1, 0.4, -0.3, -1.2, 0.2, 0.9, -0.5])
Q1 = np.array([0.9, -0.2, 0.4, -0.4, -0.6, 0.3, 1.1])


def test_leg_starts_and_ends_at_rest_where_asked():
    p = leg(Q0, Q1, LIM, "transit")
    q, qd, qdd = p.at(np.array([0.0, p.duration_s]))
    assert np.allclose(q[0], Q0) and np.allclose(q[1], Q1, atol=1e-9)
    assert np.allclose(qd, 0.0, atol=1e-9) and np.allclose(qdd, 0.0, atol=1e-9)


def test_leg_keeps_its_limits_and_is_a_straight_line_in_joint_space():
    p = leg(Q0, Q1, LIM, "transit")
    t = np.linspace(0.0, p.duration_s, 2001)
    q, qd, qdd = p.at(t)
    assert (np.abs(qd) / LIM.qd_max).max() <= 1.0
    assert (np.abs(qdd) / LIM.qdd_max).max() <= 1.0
    assert (np.abs(p.jerk(t)) / LIM.qddd_max).max() <= LEG_JERK_SHARE + 1e-9
    # Phase synchronisation: every sample on the segment Q0-Q1.
    f = (q - Q0) @ (Q1 - Q0) / ((Q1 - Q0) @ (Q1 - Q0))
    assert np.abs(q - (Q0 + f[:, None] * (Q1 - Q0))).max() < 1e-9


def test_jerk_is_the_derivative_of_acceleration():
    p = leg(Q0, Q1, LIM, "transit")
    t = np.linspace(0.01, p.duration_s - 0.01, 400)
    h = 1e-6
    _, _, a1 = p.at(t + h)
    _, _, a0 = p.at(t - h)
    fd = (a1 - a0) / (2 * h)
    j = p.jerk(t)
    # Away from the phase switches the two agree.
    ok = np.abs(fd - j).max(axis=1) < 1e-3 * LIM.qddd_max.max()
    assert ok.mean() > 0.95


def test_minimum_duration_slows_a_leg():
    fast = leg(Q0, Q1, LIM, "reposition")
    slow = leg(Q0, Q1, LIM, "reposition", min_duration_s=3 * fast.duration_s)
    assert abs(slow.duration_s - 3 * fast.duration_s) < 1e-6


def test_dwell_stands_still():
    p = dwell(Q0, 2.0, "hold")
    q, qd, _ = p.at(np.linspace(0, 2, 5))
    assert np.allclose(q, Q0) and np.allclose(qd, 0.0)
    assert p.duration_s == 2.0
