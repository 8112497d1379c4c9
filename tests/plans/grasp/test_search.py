"""The grasp search (plans/grasp/search.py): Algorithm 1 against brute force, paths, workers."""

import numpy as np
import pytest

from plans.errors import JobError
from plans.grasp.problem import RELEASE, GraspProblem, GraspSettings
from plans.grasp.search import (
    Evaluator,
    Worker,
    best_path,
    brute_force,
    path_cost,
    plan_robot,
    random_initial_path,
)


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


def test_time_limit_must_be_positive(small):
    with Evaluator(small, workers=1) as ev, pytest.raises(JobError, match="positive"):
        plan_robot(small, 0, ev, time_limit_s=0.0)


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
