import numpy as np
import pytest

from plans.errors import LayupError
from plans.placement.exact import ExactEvaluator
from plans.placement.layer1 import FeasibleSet, Layer1
from plans.placement.tasks import placement_roller
from plans.placement.types import Placement

NEAR = Placement(0.0, -0.55, np.pi / 2)  # in front of mold D, facing it
FAR = Placement(3.0, 3.0, 0.0)  # several metres beyond reach


def test_feasible_samples_stay_in_the_ring_and_sector(box_d):
    fs = FeasibleSet(box_d, min_gap_m=0.2, max_gap_m=0.6, sector=(-np.pi / 2, np.deg2rad(30)),
                     keepout=((0.0, -0.5),), keepout_m=0.2)
    V = fs.sample(np.random.default_rng(0), 300)
    assert fs.contains(V).all()
    g = fs.gap(V[:, :2])
    assert (g >= 0.2).all() and (g <= 0.6).all()
    bearing = np.arctan2(V[:, 1], V[:, 0])
    assert np.all(np.abs(bearing + np.pi / 2) <= np.deg2rad(30) + 1e-9)
    assert np.all(np.hypot(V[:, 0], V[:, 1] + 0.5) >= 0.2)
    with pytest.raises(LayupError):
        FeasibleSet(box_d, min_gap_m=0.5, max_gap_m=0.4)


def test_layer1_scores_agree_with_ik_on_an_easy_and_an_impossible_placement(
    cmap, small_task, field_d
):
    layer1 = Layer1(small_task, cmap)
    near, far = layer1.score_vectors(np.array([NEAR.as_vector(), FAR.as_vector()]))
    assert near.violations == 0 and near.reachability > 0.5
    assert far.violations == small_task.n_waypoints and far.reachability == 0.0
    assert near.key() < far.key()
    ev = ExactEvaluator(small_task, placement_roller(), field_d)
    good, bad = ev.evaluate(NEAR), ev.evaluate(FAR)
    assert good.verified and good.solved == small_task.n_waypoints
    assert not bad.verified and bad.failures[0].constraint == "position"


def test_process_force_beyond_every_voxel_makes_every_waypoint_a_violation(cmap, small_task):
    import dataclasses

    heavy = dataclasses.replace(small_task, force_n=5000.0)
    (s,) = Layer1(heavy, cmap).score_vectors(NEAR.as_vector())
    assert s.violations == heavy.n_waypoints


def test_local_search_never_makes_a_sample_worse(cmap, small_task, box_d):
    layer1 = Layer1(small_task, cmap)
    fs = FeasibleSet(box_d)
    rng = np.random.default_rng(3)
    V = fs.sample(rng, 8)
    for v, s in zip(V, layer1.score_vectors(V), strict=True):
        v2, s2 = layer1.local_search(v.copy(), fs, s)
        assert s2.key() <= s.key()
        assert fs.contains(v2).all()


def test_promising_samples_are_reproducible_with_a_seed(cmap, small_task, box_d):
    layer1 = Layer1(small_task, cmap)
    fs = FeasibleSet(box_d)
    a = layer1.promising(fs, np.random.default_rng(11))
    b = layer1.promising(fs, np.random.default_rng(11))
    c = layer1.promising(fs, np.random.default_rng(12))
    assert [p for p, _ in a] == [p for p, _ in b]
    assert [p for p, _ in a] != [p for p, _ in c]
    keys = [s.key() for _, s in a]
    assert keys == sorted(keys)


def test_the_arm_screen_blocks_a_ball_between_shoulder_and_wrist(cmap):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "robot"))
    from robot_test_fields import Ball

    from plans.placement.layer1 import arm_clear

    # Flange 0.6 m ahead of the shoulder, pointing down; a ball round the middle of the
    # shoulder-wrist line is in the way of every elbow swivel, one beside it of none.
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.6, 0.0, 0.36 - 0.126]
    T_w = np.eye(4)[None]
    assert arm_clear(cmap, None, T_w, T[None]).all()
    assert arm_clear(cmap, Ball([3.0, 0.0, 0.36], 0.2), T_w, T[None]).all()
    assert not arm_clear(cmap, Ball([0.3, 0.0, 0.36], 0.2), T_w, T[None]).any()
