import math

import numpy as np
import pytest

from plans.drape.result import drape_job
from plans.errors import InfeasibleError, JobError
from plans.grasp.plan import classify, pickups, plan_grasps, slides
from plans.grasp.problem import RELEASE, STRAIN_PENALTY, GraspProblem, GraspSettings
from plans.grasp.search import (
    Evaluator,
    Worker,
    best_path,
    brute_force,
    path_cost,
    plan_robot,
    random_initial_path,
)
from plans.job import ExpertSpec, Job, MoldSpec, PlySpec


def small_job(stages=3, edges=None):
    return Job(
        name="small",
        mold=MoldSpec(builtin="sphere"),
        ply=PlySpec(0.08, 0.08, 0.01),
        expert=ExpertSpec(n_stages=stages, grasp_edges=edges),
    )


@pytest.fixture(scope="module")
def small():
    mold, res = drape_job(small_job())
    settings = GraspSettings(max_height_m=0.06, step_m=0.01, y_range_m=0.06)
    return GraspProblem(res, mold.distance_field(), settings=settings)


def test_lifting_a_grasp_point_raises_energy_and_lowers_contact(small):
    p = small
    gp = p.nodes_of(0, 2)[len(p.nodes_of(0, 2)) // 2]
    low = p.price(0, 2, p.solve(0, 2, [(gp, (0.0, 0.0))]))
    high = p.price(0, 2, p.solve(0, 2, [(gp, p.heuristic_start(0, 2, gp, 0.04))]))
    assert high.energy_j > low.energy_j
    assert high.n_colliding <= low.n_colliding
    assert low.n_colliding > 0  # left on the mold, the flap lies on it


def test_search_matches_brute_force_on_a_small_case(small):
    with Evaluator(small, workers=1) as ev:
        bf = brute_force(small, 0, ev)
        ours = plan_robot(small, 0, ev, time_limit_s=60.0)
    assert bf.nodes_evaluated == bf.nodes_total
    assert ours.nodes_evaluated <= bf.nodes_total
    assert ours.path.cost <= bf.path.cost * 1.01 + 1e-12
    assert ours.path.cost >= bf.path.cost - 1e-9  # brute force is the optimum
    assert ours.initial_cost >= ours.path.cost
    assert [n.stage for n in ours.path.nodes] == [1, 2, 3]


def test_best_path_is_the_shortest_path(small):
    with Evaluator(small, workers=1) as ev:
        bf = brute_force(small, 1, ev)
    # any other choice of one evaluated node per stage costs at least as much
    rng = np.random.default_rng(0)
    for _ in range(50):
        nodes = [
            list(bf.evaluated[s].values())[rng.integers(len(bf.evaluated[s]))]
            for s in sorted(bf.evaluated)
        ]
        assert path_cost(small, nodes) >= bf.path.cost - 1e-12
    assert best_path(small, bf.evaluated).cost == pytest.approx(
        path_cost(small, list(bf.path.nodes))
    )


def test_random_initial_path_is_a_valid_sequence(small):
    with Evaluator(small, workers=1) as ev:
        path = random_initial_path(small, 0, ev, np.random.default_rng(3))
    assert [n.stage for n in path.nodes] == [1, 2, 3]
    assert all(small.grasp_points[n.gp].available(n.stage) for n in path.nodes)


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


def test_time_limit_must_be_positive(small):
    with Evaluator(small, workers=1) as ev, pytest.raises(JobError, match="positive"):
        plan_robot(small, 0, ev, time_limit_s=0.0)


def test_stages_that_leave_no_grasp_point_are_an_error():
    # grasp2 may only hold the y_max edge, which lies in the last stage: stage 1.. have none
    mold, res = drape_job(small_job(stages=3, edges={"grasp1": ("x_min",), "grasp2": ("x_max",)}))
    res_edges = res
    # make a stage with no grasp point: drop all grasp points of grasp2 but one conformed early
    gps = tuple(g for g in res_edges.expert.grasp_points if g.robot == 0) + tuple(
        type(g)(g.index, g.nodes, g.position, g.edge, g.robot, 1)
        for g in res_edges.expert.grasp_points
        if g.robot == 1
    )
    expert = type(res.expert)(
        res.expert.n_stages,
        res.expert.stage,
        res.expert.partition,
        res.expert.geodesic,
        gps,
        res.expert.automatic,
    )
    res2 = type(res)(
        res.job_name, res.mold_name, res.drape, expert, res.paths, res.locking_angle_rad, res.gap_m
    )
    with pytest.raises(InfeasibleError, match="stage 2 leaves no grasp point for grasp2"):
        GraspProblem(res2, mold.distance_field())


def test_weights_must_sum_to_one():
    with pytest.raises(JobError, match="sum to 1"):
        GraspSettings(w_energy=0.5, w_collision=0.5, w_regrasp=0.5)
    with pytest.raises(JobError, match="max_link_strain"):
        GraspSettings(max_link_strain=0.0)


def test_energy_gradient_matches_finite_differences_of_solves(small):
    # The envelope theorem: the held particles' reaction is the derivative of the solved
    # energy with respect to where the gripper holds, though every free particle moves too.
    p = small
    stage = 2
    gp = p.nodes_of(0, stage)[0]
    yz = (0.01, 0.03)
    state = p.solve(0, stage, [(gp, yz)])
    assert state.converged
    grad = p.energy_gradient(state, [(gp, yz)])[0]
    s = p.settings
    unit = s.w_energy / p.energy_ref_j / p.n_stages
    h = 1e-3
    fd = []
    for axis in range(2):
        step = np.eye(2)[axis] * h
        up = p.price(0, stage, p.solve(0, stage, [(gp, tuple(np.add(yz, step)))], warm=state))
        dn = p.price(0, stage, p.solve(0, stage, [(gp, tuple(np.subtract(yz, step)))], warm=state))
        fd.append(unit * (up.energy_j - dn.energy_j) / (2 * h))
    assert np.abs(grad).max() > 0
    assert np.allclose(grad, fd, rtol=2e-3, atol=1e-4 * np.abs(grad).max())


def test_a_node_searches_the_same_on_a_worker_that_did_not_probe_it(small):
    # The search takes the node's probe states as seeds, so whichever worker is free can run
    # it: the result must not depend on what that worker solved before.
    heights = [f * small.settings.max_height_m for f in small.settings.probe_fractions]
    gp = small.nodes_of(0, 2)[0]
    stages = [st for st in range(1, small.n_stages + 1) if gp in small.nodes_of(0, st)]
    prober, other = Worker(small), Worker(small)
    probes, seeds, solves, _ = prober.probe(0, gp, stages, heights)
    assert solves > 0 and set(seeds) == set(stages)
    st = stages[-1]
    here = prober.search(0, st, gp, probes[st].yz, seeds[st])
    there = other.search(0, st, gp, probes[st].yz, seeds[st])
    assert (there.yz, there.cost, there.solves) == (here.yz, here.cost, here.solves)
    assert there.solves > 0  # it did search, from the planted start


def test_link_strain_is_measured_and_priced_beyond_the_limit(small):
    p = small
    x = p.nodes.copy()
    assert p.max_strain(x) == pytest.approx(0.0, abs=1e-9)  # the draped ply is unstretched
    x[0, 0] -= 0.25 * p.link_m * (x[0, 1] - x[0, 0]) / np.linalg.norm(x[0, 1] - x[0, 0])
    assert p.max_strain(x) == pytest.approx(0.25, rel=1e-6)  # one link 25 % longer
    # Pull a grasp point far out: the flap stretches, and the price says so.
    gp = p.nodes_of(0, 3)[0]
    state = p.solve(0, 3, [(gp, (0.06, 0.06))])
    ev = p.price(0, 3, state)
    assert ev.max_strain == pytest.approx(p.max_strain(state.positions))
    loose = GraspProblem(p.result, p.field, settings=GraspSettings(
        max_height_m=0.06, step_m=0.01, y_range_m=0.06, max_link_strain=10.0))  # fmt: skip
    base = loose.price(0, 3, state).cost
    # Pulled that far the flap is over the limit, so the penalty is what this prices.
    assert ev.max_strain > p.settings.max_link_strain
    excess = ev.max_strain / p.settings.max_link_strain - 1.0
    assert ev.cost == pytest.approx(base + STRAIN_PENALTY * excess)
    # Held where it does not stretch, the same stage costs exactly the unbounded price.
    calm = p.solve(0, 3, [(gp, (0.0, 0.0))])
    assert p.price(0, 3, calm).max_strain <= p.settings.max_link_strain
    assert p.price(0, 3, calm).cost == pytest.approx(loose.price(0, 3, calm).cost)


def test_letting_go_is_final_and_costs_nothing_to_do(small):
    a, b, nan = np.zeros(3), np.array([0.1, 0.0, 0.0]), np.full(3, np.nan)
    w = small.settings.w_regrasp / small.settings.regrasp_ref_m
    assert small.transition_cost(a, b) == pytest.approx(0.1 * w)
    assert small.transition_cost(a, nan) == 0.0  # letting go
    assert small.transition_cost(nan, nan) == 0.0  # staying let go
    assert small.transition_cost(nan, a) == math.inf  # never picked up again
    many = small.transition_costs(np.array([a, nan])[:, None], np.array([b, nan])[None])
    np.testing.assert_allclose(many, [[0.1 * w, 0.0], [math.inf, 0.0]])
    assert RELEASE in small.nodes_of(0, 2)
    assert RELEASE not in small.nodes_of(0, 1)  # a robot grasps the ply before it lets go
    held = GraspProblem(small.result, small.field, settings=GraspSettings(
        max_height_m=0.06, step_m=0.01, y_range_m=0.06, allow_release=False))  # fmt: skip
    assert RELEASE not in held.nodes_of(0, 1)


def test_release_lowers_the_optimum_and_only_ends_a_sequence(small):
    # Brute force with and without the option: letting go is one more node per stage, so the
    # optimum can only fall; where it is taken, every later stage is let go too.
    held = GraspProblem(small.result, small.field, settings=GraspSettings(
        max_height_m=0.06, step_m=0.01, y_range_m=0.06, allow_release=False))  # fmt: skip
    let_go = 0
    for robot in (0, 1):
        with Evaluator(small, workers=1) as ev:
            free = brute_force(small, robot, ev)
        with Evaluator(held, workers=1) as ev:
            fixed = brute_force(held, robot, ev)
        assert free.nodes_total == fixed.nodes_total + small.n_stages - 1
        assert free.path.cost <= fixed.path.cost + 1e-12
        gps = [n.gp for n in free.path.nodes]
        if RELEASE in gps:
            assert set(gps[gps.index(RELEASE) :]) == {RELEASE}
            assert free.path.cost < fixed.path.cost
            let_go += 1
        assert all(n.gp == RELEASE or n.gp >= 0 for n in free.path.nodes)
    # On this small sphere the last stages' flaps are too short to hold within the strain
    # limit: both robots let go.
    assert let_go == 2


def test_heuristic_start_keeps_the_flap_within_reach_of_every_held_particle(small):
    p = small
    s = p.settings
    checked = 0
    for robot in (0, 1):
        for stage in range(1, p.n_stages + 1):
            fixed = p.fixed_mask(robot, stage)
            rr, cc = np.nonzero(fixed)
            for gp in [g for g in p.nodes_of(robot, stage) if g != RELEASE]:
                (ra, ca), (rb, cb) = p.grasp_points[gp].nodes
                reach = s.slack * p.link_m * np.hypot(rr - 0.5 * (ra + rb), cc - 0.5 * (ca + cb))
                for z in (0.02, s.max_height_m):
                    y, z_start = p.slack_start(robot, stage, gp, z)
                    assert z_start <= z + 1e-12  # lowered where the flap is short, never raised
                    f = p._frames[gp]
                    loc = p.grasp_points[gp].position + y * f[:, 1] + z_start * f[:, 2]
                    d = np.linalg.norm(loc - p.nodes[rr, cc], axis=1)
                    if z_start > 0.0 or (d <= reach + 1e-9).all():
                        assert (d <= reach + 1e-9).all()
                        checked += 1
                    # the search starts there, or at the nearest location the jaw reaches
                    yz = p.heuristic_start(robot, stage, gp, z)
                    assert p.reachable(gp, yz, stage)
    assert checked > 10


def test_each_robot_holds_the_ply_on_its_own_side_when_told_where_it_stands(small):
    # The small ply is split into -x and +x halves; robots standing in front (-90 deg) and
    # behind (+90 deg) keep the grasp points of their half on their side.
    p = GraspProblem(small.result, small.field, settings=small.settings,
                     sides={0: -math.pi / 2, 1: math.pi / 2})  # fmt: skip
    centre = p.nodes.reshape(-1, 3)[:, :2].mean(axis=0)
    for robot, sign in ((0, -1.0), (1, 1.0)):
        seen = set()
        for stage in range(1, p.n_stages + 1):
            gps = [g for g in p.nodes_of(robot, stage) if g != RELEASE]
            assert gps, stage
            seen |= set(gps)
            assert all(sign * (p.grasp_points[g].position[1] - centre[1]) >= 0 for g in gps)
        everywhere = {g for st in range(1, p.n_stages + 1) for g in small.nodes_of(robot, st)}
        assert seen < everywhere - {RELEASE}  # its grasp points on the far side are left out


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
