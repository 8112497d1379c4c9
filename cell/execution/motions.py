"""Motions the execution manager makes itself: joining legs, and retracing a cut step.

Everything else a robot does comes from the plan. These cover the gaps a real run has: the arm
is a little off its planned start after impedance control or braking (a short Ruckig leg joins
it), and a step cut midway (a hold, a crash) is undone along the way it came before it is run
again, which keeps the arm on paths the plan checked for collisions.
"""

from __future__ import annotations

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint

from cell.hal.trajectory import JointTrajectory
from plans.errors import LayupError
from plans.motion.knots import piece_times
from plans.motion.legs import leg
from plans.motion.limits import MotionLimits

#: Knot spacing of the trajectories made here, s (as the bundle's).
KNOT_S = 0.01
#: Share of the joint limits a retrace runs at: it goes back over the ply, so slowly.
RETRACE_SHARE = 0.1
#: Least spacing of the knots a retrace goes through, rad (max over joints).
MIN_SPACING_RAD = 1e-3
#: A retrace stops at rest where its path turns by more than this, deg.
CORNER_DEG = 30.0


class RecoveryError(LayupError):
    """No safe way back was found for a cut step."""


def join_leg(q0: np.ndarray, q1: np.ndarray, limits: MotionLimits) -> JointTrajectory | None:
    """A jerk-limited rest-to-rest leg from ``q0`` to ``q1``, or None if they coincide."""
    if np.max(np.abs(np.asarray(q1) - np.asarray(q0))) < 1e-9:
        return None
    piece = leg(q0, q1, limits, "join")
    t = piece_times(piece, KNOT_S)
    q, qd, _ = piece.at(t)
    qd[0] = qd[-1] = 0.0
    return JointTrajectory(t, q, qd)


def retrace(positions: np.ndarray, limits: MotionLimits) -> JointTrajectory | None:
    """A motion through ``positions`` (m, 7) in order, slowly, at rest where it starts and ends.

    Used to go back along a cut motion's path: the positions are that path's knots, reversed.
    The knots are thinned to at least ``MIN_SPACING_RAD`` apart first (a planned motion's knots
    crowd where it starts from rest, and a spline through steps a thousand times shorter than
    their neighbours swings wildly, which TOPP-RA rightly cannot time), then the path is cut
    where it turns by more than ``CORNER_DEG`` (where planned motions meet at rest) and each
    piece is timed rest to rest: no spline rounds a corner the plan never checked.
    """
    P = _thin(np.asarray(positions, float))
    if len(P) < 2:
        return None
    pieces = [_retrace_piece(P[a : b + 1], limits) for a, b in _corner_pieces(P)]
    t, q, qd = [pieces[0].times_s], [pieces[0].positions_rad], [pieces[0].velocities_rad_s]
    for p in pieces[1:]:
        t.append(p.times_s[1:] + t[-1][-1])
        q.append(p.positions_rad[1:])
        qd.append(p.velocities_rad_s[1:])
    return JointTrajectory(np.concatenate(t), np.concatenate(q), np.concatenate(qd))


def _thin(P: np.ndarray) -> np.ndarray:
    """The knots at least ``MIN_SPACING_RAD`` apart (max over joints), first and last kept."""
    keep = [0]
    for i in range(1, len(P)):
        if np.max(np.abs(P[i] - P[keep[-1]])) >= MIN_SPACING_RAD:
            keep.append(i)
    if keep[-1] != len(P) - 1:
        if len(keep) > 1:
            keep[-1] = len(P) - 1  # the end replaces a kept knot too close to it
        elif np.max(np.abs(P[-1] - P[0])) > 1e-9:
            keep.append(len(P) - 1)
    return P[keep]


def _corner_pieces(P: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges ``(a, b)`` of the runs of ``P`` between turns sharper than ``CORNER_DEG``."""
    d = np.diff(P, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    turns = np.flatnonzero(np.sum(d[:-1] * d[1:], axis=1) < np.cos(np.radians(CORNER_DEG))) + 1
    bounds = [0, *turns.tolist(), len(P) - 1]
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def _retrace_piece(P: np.ndarray, limits: MotionLimits) -> JointTrajectory:
    """One corner-free run of knots, timed by TOPP-RA at ``RETRACE_SHARE`` of the limits."""
    if len(P) == 2:
        return join_leg(P[0], P[1], limits.scaled(RETRACE_SHARE, RETRACE_SHARE))
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    s = s / s[-1]
    path = toppra.SplineInterpolator(s, P, bc_type="clamped")
    vlim = np.stack([-limits.qd_max, limits.qd_max], axis=1) * RETRACE_SHARE
    alim = np.stack([-limits.qdd_max, limits.qdd_max], axis=1) * RETRACE_SHARE
    cons = [
        toppra.constraint.JointVelocityConstraint(vlim),
        toppra.constraint.JointAccelerationConstraint(alim),
    ]
    grid = np.linspace(0.0, 1.0, max(2 * len(P), 100))
    algo = toppra.algorithm.TOPPRA(
        cons, path, gridpoints=grid, parametrizer="ParametrizeConstAccel"
    )
    traj = algo.compute_trajectory(0.0, 0.0)
    if traj is None:
        raise RecoveryError(
            f"no timing for the way back along the cut motion (TOPP-RA failed on {len(P)} "
            "knots); bring the arm back by hand (jog) and resume"
        )
    duration = float(traj.duration)
    n = max(2, int(np.ceil(duration / KNOT_S)) + 1)
    t = np.linspace(0.0, duration, n)
    q, qd = traj(t), traj(t, 1)
    q[0], q[-1] = P[0], P[-1]
    qd[0] = qd[-1] = 0.0
    return JointTrajectory(t, q, qd)
