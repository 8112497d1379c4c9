"""The combined grasp plan (plans/grasp/plan.py): reproducible, classified, pickups and slides."""

import math

import numpy as np

from plans.grasp.plan import classify, pickups, plan_grasps, slides
from plans.grasp.problem import RELEASE
from plans.grasp.search import (
    Evaluator,
    plan_robot,
)


def test_plan_is_reproducible_and_classified(small):
    a = plan_grasps(small, time_limit_s=30.0, workers=1)
    b = plan_grasps(small, time_limit_s=30.0, workers=1)
    # The same plan file, every stage of both robots and the combined plan, but timings.
    ja, jb = a.to_json(small), b.to_json(small)
    assert ja["robots_plan"] == jb["robots_plan"]
    assert ja["combined"] == jb["combined"]
    assert ja["problems"] == jb["problems"]
    assert a.robots[0][0].action == "grasp"
    allowed = {"hold", "reposition", "regrasp", "release", "released"}
    assert {g.action for r in a.robots for g in r[1:]} <= allowed
    for r in a.robots:
        acts = [g.action for g in r]
        if "release" in acts:  # let go once, and never picked up again
            k = acts.index("release")
            assert set(acts[k + 1 :]) <= {"released"}
            assert all(g.nodes is None and np.isnan(g.location).all() for g in r[k:])
    summary = a.summary(small.partition)
    for key in (
        "name",
        "nodes_total",
        "nodes_evaluated",
        "cost",
        "initial_cost",
        "regrasps",
        "repositions",
        "colliding_particles",
    ):
        assert key in summary["robots"][0]


def test_classify():
    a, b = np.zeros(3), np.ones(3)
    assert classify([(1, a), (1, a), (1, b), (2, b)]) == ["grasp", "hold", "reposition", "regrasp"]
    nan = np.full(3, np.nan)
    assert classify([(1, a), (RELEASE, nan), (RELEASE, nan)]) == ["grasp", "release", "released"]


def test_parallel_workers_give_the_same_plan_as_one(small):
    # A grasp point's solves depend only on its own call order, not on which worker ran it,
    # so spreading the simulations over workers changes nothing but the time.
    with Evaluator(small, workers=2) as ev:
        two = plan_robot(small, 1, ev, time_limit_s=30.0)
    with Evaluator(small, workers=1) as ev:
        one = plan_robot(small, 1, ev, time_limit_s=30.0)
    assert math.isfinite(two.path.cost)
    assert two.path.cost == one.path.cost
    assert [(n.gp, n.yz) for n in two.path.nodes] == [(n.gp, n.yz) for n in one.path.nodes]
    assert two.solves == one.solves


def test_a_regrasp_finds_its_new_point_where_the_let_go_ply_hangs(small):
    p = small
    g0 = [g for g in p.nodes_of(0, 1) if g != RELEASE]
    new = [g for g in p.nodes_of(0, 2) if g != RELEASE and g != g0[0]][0]
    other = [g for g in p.nodes_of(1, 1) if g != RELEASE][0]
    high = (0.0, 0.04)
    holds = [[(g0[0], high), (other, high)], [(new, high), (other, high)]]
    supported = pickups(p, holds, [["grasp", "regrasp"], ["grasp", "hold"]])[(0, 2)]
    alone = pickups(p, holds, [["grasp", "regrasp"], ["grasp", "regrasp"]])
    unsupported = alone[(0, 2)]
    assert set(alone) == {(0, 2), (1, 2)}
    # Let go of, the new point hangs below where it is to be held; held by nothing at all,
    # no higher than with the other gripper holding the ply up.
    assert supported[2] < p.location(new, high)[2] - 0.01
    assert unsupported[2] <= supported[2] + 1e-6
    # It is the point's place in that equilibrium.
    a, b = p.grasp_points[new].nodes
    state = p.solve(None, 2, [(other, high)])
    np.testing.assert_allclose(supported, 0.5 * (state.positions[a] + state.positions[b]))


def test_a_search_cut_by_its_time_limit_says_the_plan_depends_on_the_machine(small):
    cut = plan_grasps(small, time_limit_s=1e-3, workers=1)
    assert all(s.stop_reason == "time limit" for s in cut.searches)
    assert sum("stopped at its time limit" in p for p in cut.problems) == 2
    converged = plan_grasps(small, time_limit_s=60.0, workers=1)
    assert not any("time limit" in p for p in converged.problems)


def _edge_neighbour(p, gp, steps):
    """The grasp point ``steps`` pairs along the same edge from ``gp``, or None."""
    g = p.grasp_points[gp]
    axis = 0 if g.edge in ("x_min", "x_max") else 1
    lo = min(n[axis] for n in g.nodes) + steps
    for h in p.grasp_points:
        if h.edge == g.edge and min(n[axis] for n in h.nodes) == lo:
            return h.index
    return None


def test_a_regrasp_slides_along_the_edge_and_keeps_the_ply_up(small):
    p = small
    link = p.link_m
    high = (0.0, 0.04)
    for g0 in (g for g in p.nodes_of(0, 1) if g != RELEASE):
        for steps in (2, -2, 3, -3):
            new = _edge_neighbour(p, g0, steps)
            if new is not None and p.grasp_points[new].available(2):
                break
        else:
            continue
        break
    other = [g for g in p.nodes_of(1, 1) if g != RELEASE][0]
    holds = [[(g0, high), (other, high)], [(new, high), (other, high)]]
    acts = [["grasp", "regrasp"], ["grasp", "hold"]]
    way = slides(p, holds, acts)[(0, 2)]
    # From the old point where it is held, one link a step along the edge to the new one.
    np.testing.assert_allclose(way[0], p.location(g0, high), atol=1e-9)
    assert len(way) == abs(steps) + 1
    np.testing.assert_allclose(np.linalg.norm(np.diff(way, axis=0), axis=1), link, rtol=0.1)
    # Supported all the way, the new point ends higher than where it falls when let go of.
    fallen = pickups(p, holds, acts)[(0, 2)]
    assert way[-1][2] > fallen[2] + 0.005


def test_no_slide_from_one_edge_to_another_or_over_a_tacked_edge(small):
    p = small
    high = (0.0, 0.04)
    g0 = [g for g in p.nodes_of(0, 1) if g != RELEASE][0]
    other = [g for g in p.nodes_of(1, 1) if g != RELEASE][0]
    acts = [["grasp", "regrasp"], ["grasp", "hold"]]
    edge = p.grasp_points[g0].edge
    # The small ply's robots hold one edge each: a point on the other edge stands for a
    # regrasp that would have to turn a corner.
    far = next(g.index for g in p.grasp_points if g.edge != edge)
    assert slides(p, [[(g0, high), (other, high)], [(far, high), (other, high)]], acts) == {}
    new = _edge_neighbour(p, g0, 2) or _edge_neighbour(p, g0, -2)
    holds = [[(g0, high), (other, high)], [(new, high), (other, high)]]
    assert (0, 2) in slides(p, holds, acts)
    # The same run with one of its edge nodes tacked before stage 2: no slide.
    (a, b), (c, d) = p.grasp_points[g0].nodes, p.grasp_points[new].nodes
    between = sorted({a, b, c, d})[1]
    saved = p.stage
    try:
        p.stage = saved.copy()
        p.stage[between] = 1
        assert slides(p, holds, acts) == {}
    finally:
        p.stage = saved
