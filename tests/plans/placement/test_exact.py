import numpy as np

from plans.placement.anytime import (
    anytime_search,
    layer1_sampler,
    random_sampler,
    split_paths,
)
from plans.placement.exact import ExactEvaluator
from plans.placement.layer1 import FeasibleSet, Layer1
from plans.placement.tasks import placement_roller
from plans.robot.ik import ConstraintSequence, path_twists


def _recheck(ev, evaluation):
    """Every waypoint's configuration meets every constraint, checked afresh by the IK."""
    pl = evaluation.placement
    n = 0
    for k, Q in enumerate(evaluation.q):
        targets = ev.targets(pl, k, alternative=evaluation.variants[k] in (1, 3))
        if evaluation.T_flange_tcp:  # the TCPs actually used (variant 2: assigned anew)
            tcps = evaluation.T_flange_tcp[k]
            targets = [
                type(t)(t.T_base_target, c, t.cone_rad)
                for t, c in zip(targets, tcps, strict=False)
            ]
        ik = ev._ik(pl, k)
        twists, dts = path_twists(targets, ev.task.speed_mps)
        assert not np.isnan(Q).any()
        for i, (t, q) in enumerate(zip(targets, Q, strict=True)):
            q_prev = Q[i - 1] if i else None
            dt = dts[i] if i else None
            assert ik.check(q, t, q_prev=q_prev, twist=twists[i], transition_time_s=dt) == ()
            assert ev.robot.limits.contains(q)
            n += 1
    return n


def test_anytime_search_on_both_cores_finds_a_placement_the_ik_confirms(
    cmap, small_task, field_d, box_d
):
    ev = ExactEvaluator(small_task, placement_roller(), field_d)
    sampler = layer1_sampler(Layer1(small_task, cmap), FeasibleSet(box_d))
    res = anytime_search(ev, sampler, time_limit_s=20.0, seed=1, workers=2)
    assert res.accepted and res.best.verified
    assert res.time_to_first_s is not None and res.time_to_first_s <= res.elapsed_s
    # A sample's time is its chunks' span on the workers, within the search's own time.
    assert 0.0 < res.best.time_s <= res.time_to_first_s
    assert _recheck(ev, res.best) == small_task.n_waypoints == res.best.solved
    # The same seed gives the same placement, whatever the process timing.
    again = anytime_search(ev, sampler, time_limit_s=20.0, seed=1, workers=2)
    assert again.best.placement == res.best.placement


def test_chunks_cover_every_path_once(small_task, field_d):
    ev = ExactEvaluator(small_task, placement_roller(), field_d)
    n_paths = len(small_task.T_mold_waypoints)
    chunks = split_paths(ev, 2)
    assert sorted(k for c in chunks for k in c) == list(range(n_paths))
    assert len(chunks) == 2
    # The anytime loop deals finer chunks (several per worker); still each path once, in order.
    fine = split_paths(ev, 6)
    assert [k for c in fine for k in c] == list(range(n_paths))
    assert 2 < len(fine) <= min(6, n_paths)


def test_merged_chunks_take_the_span_of_their_runs(small_task, field_d):
    import dataclasses

    from plans.placement.anytime import merge
    from plans.placement.types import Placement

    ev = ExactEvaluator(small_task, placement_roller(), field_d)
    n = len(small_task.T_mold_waypoints)
    chunks = split_paths(ev, 2)
    parts = [dataclasses.replace(ev.evaluate(Placement(0.0, -0.7, 90.0), c), time_s=1.0)
             for c in chunks]  # fmt: skip
    # Three chunks' worth of time on two workers: the span, not the longest chunk.
    assert merge(parts, n, chunks, [(10.0, 11.0), (10.0, 12.5)]).time_s == 2.5
    assert merge(parts, n, chunks).time_s == 1.0
    whole = ev.evaluate(Placement(0.0, -0.7, 90.0))
    merged = merge(parts, n, chunks)
    assert merged.solved == whole.solved and merged.waypoints == whole.waypoints


def test_a_sample_stops_after_two_failed_waypoints(small_task, field_d):
    from plans.placement.types import Placement

    ev = ExactEvaluator(small_task, placement_roller(), field_d, max_failures=2)
    far = ev.evaluate(Placement(3.0, 3.0, 0.0))
    assert len(far.failures) == 2 and far.solved == 0 and not far.verified
    # Baseline 1 applies every constraint at once, on random samples.
    b1 = ExactEvaluator(small_task, placement_roller(), field_d,
                        sequence=ConstraintSequence.ALL_AT_ONCE)
    res = anytime_search(b1, random_sampler(FeasibleSet((-0.15, 0.15, -0.15, 0.15))),
                         time_limit_s=10.0, seed=0, workers=1, stop_at_first=False,
                         max_samples=3)
    assert res.samples_tried == 3 and all(s is None for s in res.scores)
