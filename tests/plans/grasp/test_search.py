import math

import numpy as np
import pytest

from plans.drape.result import drape_job
from plans.errors import InfeasibleError, JobError
from plans.grasp.plan import classify, plan_grasps
from plans.grasp.problem import GraspProblem, GraspSettings
from plans.grasp.search import (
    Evaluator,
    _owners,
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
    assert [g.gp for g in a.robots[0]] == [g.gp for g in b.robots[0]]
    np.testing.assert_allclose([g.location for g in a.robots[1]], [g.location for g in b.robots[1]])
    assert a.robots[0][0].action == "grasp"
    assert {g.action for r in a.robots for g in r[1:]} <= {"hold", "reposition", "regrasp"}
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


def test_grasp_points_are_dealt_to_workers_by_their_probe_work(small):
    stages = range(1, small.n_stages + 1)
    count = {}
    for st in stages:
        for gp in small.nodes_of(0, st):
            count[gp] = count.get(gp, 0) + 1
    owner = _owners(small, 0, 2)
    assert set(owner) == set(count) and set(owner.values()) == {0, 1}
    load = [sum(c for gp, c in count.items() if owner[gp] == k) for k in (0, 1)]
    assert abs(load[0] - load[1]) <= max(count.values())  # greedy: within one chain
    assert _owners(small, 0, 2) == owner  # a function of the problem alone
    assert set(_owners(small, 0, 1).values()) == {0}
