"""The gripper's approach to grasp locations, shared by the grasp planner and the placement."""

import numpy as np
import pytest

from plans.drape.result import drape_job
from plans.errors import InfeasibleError
from plans.grasp.approach import (
    JAW_CLEARANCE_M,
    PLANNING_MARGIN_M,
    JawApproach,
    approach_frames,
)
from plans.grasp.plan import plan_grasps
from plans.grasp.problem import RELEASE, GraspProblem, GraspSettings
from plans.job import ExpertSpec, Job, MoldSpec, PlySpec, builtin_job
from plans.placement.exact import IK_CLEARANCE_M
from plans.placement.tasks import GraspLocation, grasp_task


def _small_result():
    job = Job(
        name="small",
        mold=MoldSpec(builtin="sphere"),
        ply=PlySpec(0.08, 0.08, 0.01),
        expert=ExpertSpec(n_stages=3),
    )
    return drape_job(job)


@pytest.fixture(scope="module")
def mold_d():
    mold, res = drape_job(builtin_job("D"))
    return mold, res, GraspProblem(res, mold.distance_field())


def test_jaw_clearance_is_the_placement_ik_clearance():
    assert JAW_CLEARANCE_M == IK_CLEARANCE_M


def test_approach_frames_are_rotations_that_approach_into_the_ply_tilted_down():
    rng = np.random.default_rng(3)
    edge = rng.normal(size=(20, 3))
    edge /= np.linalg.norm(edge, axis=1, keepdims=True)
    out = np.cross(edge, [0.0, 0.0, 1.0])
    out[:, 2] = 0.0
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    T = approach_frames(rng.normal(size=(20, 3)), edge, out, np.deg2rad(15.0))
    R = T[:, :3, :3]
    assert np.allclose(R.transpose(0, 2, 1) @ R, np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, :, 1], edge)  # the jaw along the edge
    z = R[:, :, 2]
    assert np.all(np.sum(z * out, axis=1) < 0.0)  # into the ply
    assert np.all(z[:, 2] < 0.0)  # and down


def test_what_the_planner_may_choose_the_placement_accepts(mold_d):
    """Every lattice location the planner's jaw test keeps passes the placement's own test."""
    mold, res, p = mold_d
    field = mold.distance_field()
    lattice = p._lattice()
    for gp in (0, len(p.grasp_points) // 2, len(p.grasp_points) - 1):
        ok = p.reachable_many(gp, lattice)
        assert 0 < ok.sum() < len(lattice)  # the check decides something on this mold
        f = p._frames[gp]
        locs = [GraspLocation(p.location(gp, yz), f[:, 0], f[:, 1]) for yz in lattice]
        task = grasp_task(locs, "grasp1", field, neighbourhood_m=0.0)
        impossible = set(task.cone_clearance.impossible(IK_CLEARANCE_M).tolist())
        kept = set(np.flatnonzero(ok).tolist())
        assert not kept & impossible
        # at the grasp point itself the open jaw reaches into the mold
        assert not p.reachable(gp, (0.0, 0.0))


def test_planned_locations_are_all_reachable_by_the_jaw():
    """Both robots' final locations, after the combined refinement, pass the jaw test."""
    mold, res = _small_result()
    settings = GraspSettings(max_height_m=0.06, step_m=0.01, y_range_m=0.06)
    p = GraspProblem(res, mold.distance_field(), settings=settings)
    lattice = p._lattice()
    assert not all(p.reachable_many(g.index, lattice).all() for g in p.grasp_points)
    plan = plan_grasps(p, time_limit_s=20.0, workers=1)
    jaw = JawApproach(mold.distance_field(), clearance_m=JAW_CLEARANCE_M + PLANNING_MARGIN_M)
    for seq in plan.robots:
        for g in seq:
            if g.gp == RELEASE:
                continue  # let go: no location
            f = p._frames[g.gp]
            assert jaw.reachable(g.location[None], f[None, :, 0], f[None, :, 1])[0], g


class _Solid:
    """A field that is inside the mold everywhere: no location is reachable."""

    def distance(self, p):
        return np.zeros(len(np.asarray(p).reshape(-1, 3)))


def test_a_stage_whose_grasp_points_the_jaw_cannot_reach_is_an_error():
    _, res = _small_result()
    with pytest.raises(InfeasibleError, match="open jaw of the gripper cannot approach"):
        GraspProblem(res, _Solid())
    # without the check the same problem is accepted (the paper's search over the lattice)
    GraspProblem(res, _Solid(), settings=GraspSettings(jaw_check=False))


def test_jaw_reachability_is_monotone_in_the_clearance(mold_d):
    mold, _, p = mold_d
    gp = 0
    f = p._frames[gp]
    pos = np.array([p.location(gp, yz) for yz in p._lattice()])
    n = len(pos)
    args = (pos, np.tile(f[:, 0], (n, 1)), np.tile(f[:, 1], (n, 1)))
    loose = JawApproach(mold.distance_field(), clearance_m=0.001).reachable(*args)
    strict = JawApproach(mold.distance_field(), clearance_m=0.02).reachable(*args)
    assert np.all(loose >= strict) and loose.sum() > strict.sum()
