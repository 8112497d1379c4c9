"""The keep-out of arms placed before the grasping robots, in the planner and the grasp task."""

import numpy as np
import pytest

from plans.drape.result import drape_job
from plans.grasp.approach import ArmKeepout, JawApproach
from plans.grasp.problem import GraspProblem
from plans.job import builtin_job
from plans.placement.tasks import KEEPOUT_CONE_RAD, GraspLocation, grasp_task
from plans.robot.tcp_assignment import flange_poses


def _brute(keepout, pts, radii, stage):
    used = (keepout.stages[:, 0] <= stage) & (keepout.stages[:, 1] >= stage)
    c = keepout.centres[used].reshape(-1, 3)
    r = np.tile(keepout.radii, int(used.sum()))
    if not len(c):
        return np.full(len(pts), np.inf)
    return (np.linalg.norm(pts[:, None] - c[None], axis=2) - r).min(axis=1) - radii


@pytest.fixture(scope="module")
def arm():
    """An arm-like chain of spheres in 40 configurations over stages 1-3 (none in 4)."""
    rng = np.random.default_rng(3)
    n, m = 40, 12
    base = np.linspace([0.0, 0.0, 0.1], [0.4, 0.1, 0.5], m)
    centres = (
        base[None] + 0.05 * rng.standard_normal((n, 1, 3)) + 0.01 * rng.standard_normal((n, m, 3))
    )
    radii = np.repeat([0.08, 0.06, 0.04, 0.01], 3)
    stages = np.array([[1 + i % 3, 1 + i % 3] for i in range(n)])
    return ArmKeepout(centres, radii, stages, clearance_m=0.02)


def test_keepout_decides_the_clearance_exactly_and_gives_exact_gaps_below_it(arm):
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, -0.3, -0.1], [0.7, 0.4, 0.8], (3000, 3))
    radii = rng.uniform(0.005, 0.09, len(pts))
    for stage in (1, 2, 3):
        truth = _brute(arm, pts, radii, stage)
        fast = arm.clearance(pts, radii, stage)
        exact = arm.clearance(pts, radii, stage, exact=True)
        assert np.array_equal(fast >= 0.02, truth >= 0.02)
        assert np.array_equal(arm.clear(pts, radii, stage), truth >= 0.02)
        near = truth < 0.02
        assert 0.1 < near.mean() < 0.9  # both cases are exercised
        assert np.all(fast[near] >= truth[near] - 1e-12)  # an upper bound below
        np.testing.assert_allclose(exact[near], truth[near], rtol=0, atol=1e-12)
    assert np.isinf(arm.clearance(pts, radii, 4)).all()  # no configuration in stage 4


@pytest.fixture(scope="module")
def mold_d():
    """Mold D's drape, distance field, grasp problem (no keep-out) and jaw approach."""
    mold, res = drape_job(builtin_job("D"))
    field = mold.distance_field()
    return res, field, GraspProblem(res, field), JawApproach(field)


def _location(problem, gp, yz):
    f = problem._frames[gp]
    return problem.location(gp, yz), f[:, 0], f[:, 1]


def test_an_arm_at_a_location_blocks_it_in_its_stage_only(mold_d):
    res, field, problem, jaw = mold_d
    gp = problem.nodes_of(0, 1)[0]
    pos, ex, ey = _location(problem, gp, (0.0, 0.12))
    assert jaw.reachable(pos[None], ex[None], ey[None])[0]
    # One arm configuration, used in stage 2 only, with a sphere where the gripper holds.
    block = ArmKeepout(pos[None, None] + [[[0.0, 0.0, 0.03]]], np.array([0.05]),
                       np.array([[2, 2]]), 0.02)  # fmt: skip
    free = ArmKeepout(pos[None, None] + [[[0.0, 0.0, 1.5]]], np.array([0.05]),
                      np.array([[2, 2]]), 0.02)  # fmt: skip
    args = (pos[None], ex[None], ey[None])
    assert not jaw.reachable(*args, keepout=block, stage=2)[0]
    assert jaw.reachable(*args, keepout=block, stage=1)[0]
    assert jaw.reachable(*args, keepout=free, stage=2)[0]
    with pytest.raises(ValueError, match="stage"):
        jaw.reachable(*args, keepout=block)
    # The planner's memo keeps stages apart.
    keep = GraspProblem(res, field, keepout=block)
    assert keep.reachable(gp, (0.0, 0.12), 1) and not keep.reachable(gp, (0.0, 0.12), 2)
    assert keep.reachable(gp, (0.0, 0.12))  # the mold alone


def test_the_clear_tilt_keeps_tool_and_wrist_clear_of_mold_and_arm(mold_d):
    _, field, problem, jaw = mold_d
    gp = problem.nodes_of(0, 1)[0]
    pos, ex, ey = _location(problem, gp, (0.03, 0.10))
    T = jaw.frames(pos[None], ex[None], ey[None])
    # An obstacle beside the cone's centre orientation: some tilts clear it, others do not.
    centre = flange_poses(T, jaw.T_flange_tcp[None], np.zeros(1)).reshape(4, 4)
    tip = centre[:3, :3] @ jaw.spheres.centers_flange.T
    obstacle = (tip.T + centre[:3, 3])[-1] + 0.09 * centre[:3, 0]
    arm = ArmKeepout(obstacle[None, None], np.array([0.04]), np.array([[1, 1]]), 0.02)
    ok, tilt = jaw.clear_tilt(pos[None], ex[None], ey[None], arm, 1)
    assert ok[0]
    T_f = flange_poses(T, jaw.T_flange_tcp[None], tilt).reshape(4, 4)
    c = (T_f[:3, :3] @ jaw.spheres.centers_flange.T).T + T_f[:3, 3]
    assert (_brute(arm, c, jaw.spheres.radii, 1) >= 0.02).all()
    assert (field.distance(c) - jaw.spheres.radii >= jaw.clearance_m).all()
    # The cone centre itself is blocked, so the answer is a tilt.
    c0 = (centre[:3, :3] @ jaw.spheres.centers_flange.T).T + centre[:3, 3]
    assert not (_brute(arm, c0, jaw.spheres.radii, 1) >= 0.02).all()
    assert tilt[0] != 0.0

    # The grasp task holds that tilt within a degree.
    loc = GraspLocation(pos, ex, ey, (1, 1), gp)
    task = grasp_task([loc], "grasp1", field, keepout=arm)
    assert task.cone_rad == KEEPOUT_CONE_RAD
    T_held = flange_poses(task.T_mold_waypoints[0], jaw.T_flange_tcp[None], np.zeros(1))
    np.testing.assert_allclose(T_held.reshape(4, 4), T_f, atol=1e-12)
    assert task.options_valid[0].any()
