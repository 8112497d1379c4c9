"""The grasp problem (plans/grasp/problem.py): stage states, prices, strain, release, sides."""

import math

import numpy as np
import pytest
from grasp_jobs import small_job

from plans.drape.result import drape_job
from plans.errors import InfeasibleError, JobError
from plans.grasp.problem import RELEASE, STRAIN_PENALTY, GraspProblem, GraspSettings


def test_lifting_a_grasp_point_raises_energy_and_lowers_contact(small):
    p = small
    gp = p.nodes_of(0, 2)[len(p.nodes_of(0, 2)) // 2]
    low = p.price(0, 2, p.solve(0, 2, [(gp, (0.0, 0.0))]))
    high = p.price(0, 2, p.solve(0, 2, [(gp, p.heuristic_start(0, 2, gp, 0.04))]))
    assert high.energy_j > low.energy_j
    assert high.n_colliding <= low.n_colliding
    assert low.n_colliding > 0  # left on the mold, the flap lies on it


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
