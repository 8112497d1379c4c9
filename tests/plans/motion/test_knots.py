import numpy as np

from plans.hermite import hermite
from plans.motion.knots import reconstruction_error, timeline_knots
from plans.motion.legs import dwell, leg
from plans.motion.limits import MotionLimits

LIM = MotionLimits.iiwa14()


def test_hermite_reproduces_a_cubic_and_its_derivatives():
    rng = np.random.default_rng(3)
    c = rng.normal(size=(4, 7))

    def f(t, k=0):
        t = t[:, None]
        return [c[0] + c[1] * t + c[2] * t**2 + c[3] * t**3,
                c[1] + 2 * c[2] * t + 3 * c[3] * t**2,
                2 * c[2] + 6 * c[3] * t,
                6 * c[3] + 0 * t][k]  # fmt: skip

    tk = np.array([0.0, 0.3, 0.35, 1.0])
    t = np.linspace(0, 1, 101)
    q, qd, qdd, qddd = hermite(tk, f(tk), f(tk, 1), t)
    for got, k in ((q, 0), (qd, 1), (qdd, 2), (qddd, 3)):
        assert np.allclose(got, f(t, k), atol=1e-9)


def test_knots_of_a_timeline_are_the_motion():
    q0 = np.zeros(7)
    q1 = np.array([0.5, -0.4, 0.3, -0.9, 0.2, 0.6, -0.7])
    a = leg(q0, q1, LIM, "transit")
    b = dwell(q1, 1.0, "hold")
    c = leg(q1, q0, LIM, "transit")
    pieces = [(0.0, 1, a), (a.duration_s, 1, b), (a.duration_s + 1.0, 1, c)]
    kn = timeline_knots(pieces)
    assert np.all(np.diff(kn[0]) > 0)
    assert abs(kn[0][-1] - (2 * a.duration_s + 1.0)) < 1e-9
    assert reconstruction_error(pieces, kn) < 1e-6
    # Knots at Ruckig's phase switches: the interpolation's jerk is the leg's.
    mid = 0.5 * (kn[0][1:] + kn[0][:-1])
    _, _, _, j = hermite(*kn, mid)
    assert (np.abs(j) / LIM.qddd_max).max() <= 1.0


def test_stretched_legs_knots_keep_the_jerk_limit():
    # A leg stretched to a longer duration (a slow carry) can have profile switches
    # microseconds apart; its knots' interpolation must still be the motion, within limits.
    rng = np.random.default_rng(0)
    worst_jerk, worst_err = 0.0, 0.0
    for _ in range(100):
        a = rng.uniform(-1.0, 1.0, 7)
        b = a + rng.uniform(-0.3, 0.3, 7)
        fast = leg(a, b, LIM, "reposition")
        p = leg(a, b, LIM, "reposition", min_duration_s=fast.duration_s * rng.uniform(1.0, 8.0))
        pieces = [(0.0, 1, p)]
        t, q, qd = knots = timeline_knots(pieces)
        _, _, _, j = hermite(t, q, qd, 0.5 * (t[1:] + t[:-1]))
        worst_jerk = max(worst_jerk, float((np.abs(j) / LIM.qddd_max).max()))
        worst_err = max(worst_err, reconstruction_error(pieces, knots))
    assert worst_jerk <= 1.0
    assert worst_err < 1e-5
