"""Baseline 2 of Table 5: placement by nonlinear optimisation of the reachability error (Eq. 11).

Nelder-Mead over (x, y, yaw) of the aggregated IK error over all waypoints, without early
termination. It exists to be compared against; baseline 1 (random samples, every constraint at
once) is :func:`plans.placement.anytime.random_sampler` with ``ConstraintSequence.ALL_AT_ONCE``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from plans.placement.exact import ExactEvaluator
from plans.placement.layer1 import FeasibleSet
from plans.placement.types import Evaluation, Placement

# Violation amounts of different constraints, each brought to "1 means clearly violated".
_SCALE = {"position": 0.01, "orientation": 0.1, "tolerance_cone": 0.1, "collision": 0.01}


def reachability_error(ev: Evaluation) -> float:
    """RE of Eq. 11: failed waypoints plus how badly they fail, per waypoint of the task."""
    miss = ev.waypoints - ev.solved
    amount = sum(min(f.amount / _SCALE.get(f.constraint, 1.0), 1.0) for f in ev.failures)
    return (miss + amount) / max(ev.waypoints, 1)


@dataclass(frozen=True)
class OptimisationRun:
    """One baseline-2 run from one random start.

    Attributes:
        start: the random initial placement.
        best: the best evaluation seen (verified if a solution was found).
        evaluations: objective evaluations (each a full IK over all waypoints).
        time_s: wall time (s).
        stopped_by_budget: the time budget ended the run before the optimiser did.
    """

    start: Placement
    best: Evaluation
    evaluations: int
    time_s: float
    stopped_by_budget: bool


class _Done(Exception):
    pass


def optimise_placement(
    evaluator: ExactEvaluator,
    start: Placement,
    feasible: FeasibleSet,
    budget_s: float = 60.0,
    max_evaluations: int = 60,
) -> OptimisationRun:
    """Minimise RE over (x, y, yaw) from ``start`` (Nelder-Mead), stopping at a solution.

    ``evaluator`` should not stop early (``max_failures`` above the waypoint count) so that
    the objective is defined everywhere; placements outside the feasible set cost 2.
    """
    t0 = time.perf_counter()
    z = start.z_m
    best: list[Evaluation] = []
    count = [0]
    budget_hit = [False]

    def f(x: np.ndarray) -> float:
        if time.perf_counter() - t0 > budget_s:
            budget_hit[0] = True
            raise _Done
        v = np.array([x[0], x[1], x[2], z])
        if not feasible.contains(v).all():
            return 2.0
        ev = evaluator.evaluate(Placement.from_vector(v))
        count[0] += 1
        if not best or reachability_error(ev) < reachability_error(best[0]):
            best[:] = [ev]
        if ev.verified:
            raise _Done
        return reachability_error(ev)

    x0 = start.as_vector()[:3]
    simplex = np.array([x0, x0 + [0.05, 0, 0], x0 + [0, 0.05, 0], x0 + [0, 0, np.deg2rad(15)]])
    try:
        minimize(
            f,
            x0,
            method="Nelder-Mead",
            options={"initial_simplex": simplex, "maxfev": max_evaluations, "xatol": 1e-3},
        )
    except _Done:
        pass
    if not best:
        best = [evaluator.evaluate(start)]
        count[0] += 1
    return OptimisationRun(start, best[0], count[0], time.perf_counter() - t0, budget_hit[0])
