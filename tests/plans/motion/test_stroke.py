"""A drape stroke over mold C's dome, densified and timed: the roller stays on the surface."""

import numpy as np
import pytest

from plans.drape.result import drape_job
from plans.errors import InfeasibleError
from plans.job import builtin_job
from plans.motion.limits import MotionLimits
from plans.motion.stroke import MAX_SPACING_M, densify_stroke, time_stroke
from plans.motion.verify import check_rolling
from plans.placement.exact import ExactEvaluator
from plans.placement.tasks import drape_task, placement_roller
from plans.placement.types import Placement

LIM = MotionLimits.iiwa14()
SPEED = 0.03


@pytest.fixture(scope="module")
def stroke_c():
    job = builtin_job("C")
    mold, result = drape_job(job)
    field = mold.distance_field()
    # The stroke whose frames turn most: over the dome's shoulder.
    turn = [float(np.arccos(np.clip(np.einsum("i,i", p.rotations[0][:, 2],
                                              p.rotations[-1][:, 2]), -1, 1)))
            for p in result.paths]  # fmt: skip
    k = int(np.argmax(turn))
    path = result.paths[k]
    task = drape_task([path], field, speed_mps=SPEED)
    roller = placement_roller()
    ev = ExactEvaluator(task, roller, field)
    placement = Placement(-0.077, -0.587, np.deg2rad(91.3))  # where layup place stands it
    e = ev.evaluate(placement)
    assert e.verified, e.failures
    ik = ev._ik(placement, 0)
    T = placement.T_mold_robot
    dense = densify_stroke(k, path, e.q[0], e.T_flange_tcp[0], e.variants[0], mold.surface,
                           ik, roller, SPEED, T, task.cone_rad)  # fmt: skip
    return mold, path, ev, roller, T, dense


def test_densified_waypoints_are_close_and_keep_the_originals(stroke_c):
    _, path, _, _, _, dense = stroke_c
    assert np.diff(dense.s_m).max() <= MAX_SPACING_M + 1e-9
    assert dense.original.sum() == len(path.positions)
    assert np.allclose(dense.T_mold_waypoint[dense.original][:, :3, 3], path.positions)
    assert len(dense.s_m) > len(path.positions)


def test_roller_stays_on_the_surface_between_waypoints(stroke_c):
    mold, path, ev, roller, T, dense = stroke_c
    timed = time_stroke(dense, ev.robot, LIM, roller, SPEED, mold.surface, T)
    t = np.arange(0.0, timed.duration_s, 0.01)
    q, qd, qdd = timed.at(t)
    from plans.motion.knots import timeline_knots
    from plans.motion.legs import Piece

    piece = Piece("roll", "stroke", timed.duration_s, dense.q[0], dense.q[-1], timed)
    knots = timeline_knots([(0.0, 1, piece)])
    roll = check_rolling(knots, [(0, 0.0, timed.duration_s)], ev.robot, roller, T,
                         mold.surface, [path], SPEED)  # fmt: skip
    assert roll.axle_error_m <= 1e-3
    assert roll.max_depth_m <= 1e-3
    assert roll.speed_ratio <= 1.01
    assert roll.waypoint_miss_m <= 2e-3
    assert (np.abs(qd) / LIM.qd_max).max() <= 1.0
    assert (np.abs(qdd) / LIM.qdd_max).max() <= 1.0
    # Time-optimal, not merely feasible: faster than rolling waypoint to waypoint.
    from plans.motion.baseline import stroke_baseline_s

    assert timed.duration_s < stroke_baseline_s(dense, LIM, SPEED)


def test_joint_interpolation_alone_leaves_the_surface(stroke_c):
    # The check above can fail: rolling straight joint lines between the placement's
    # waypoints (no densification, no spline) takes the roller off the dome.
    mold, path, ev, roller, T, dense = stroke_c
    Q = dense.q[dense.original]
    f = np.linspace(0, 1, 21)[1:-1, None]
    mids = np.concatenate([Q[i] + f * (Q[i + 1] - Q[i]) for i in range(len(Q) - 1)])
    c = (T @ ev.robot.fk_batch(mids, roller.T_flange_axle))[:, :3, 3]
    from plans.motion.verify import _signed_distance

    err = np.abs(_signed_distance(mold.surface, c) - roller.radius_m).max()
    dense_err = np.abs(_signed_distance(mold.surface, (T @ ev.robot.fk_batch(
        dense.q, roller.T_flange_axle))[:, :3, 3]) - roller.radius_m).max()  # fmt: skip
    assert err > dense_err


def test_slower_joints_slow_the_stroke(stroke_c):
    mold, path, ev, roller, T, dense = stroke_c
    fast = time_stroke(dense, ev.robot, LIM, roller, SPEED, mold.surface, T)
    crawl = LIM.scaled(speed=0.02, acceleration=0.02)
    slow = time_stroke(dense, ev.robot, crawl, roller, SPEED, mold.surface, T)
    assert slow.duration_s > 2 * fast.duration_s  # the joints, not the cap, decide
    _, qd, _ = slow.at(np.linspace(0, slow.duration_s, 2000))
    assert (np.abs(qd) / crawl.qd_max).max() <= 1.0


def test_an_unreachable_stroke_is_an_error_naming_it(stroke_c):
    mold, path, ev, roller, T, dense = stroke_c
    far = Placement(-0.077, -1.6, np.deg2rad(91.3))
    ik = ev._ik(far, 0)
    with pytest.raises(InfeasibleError, match=f"stroke {dense.index} .*constraint"):
        densify_stroke(dense.index, path, dense.q[dense.original],
                       dense.T_flange_tcp[dense.original], 0, mold.surface, ik, roller, SPEED,
                       far.T_mold_robot, np.deg2rad(10.0))  # fmt: skip
