import numpy as np
import pytest
from robot_test_fields import Ball, HalfSpace

from plans.errors import LayupError
from plans.robot.ik import (
    ConstrainedIk,
    Constraint,
    ConstraintSequence,
    IkResult,
    IkSettings,
    IkTarget,
    path_twists,
    solve_path,
)
from plans.robot.model import Iiwa14, JointLimits
from plans.robot.se3 import angle_between, make_transform, rot_y
from plans.robot.spheres import SphereModel
from plans.robot.tools import Gripper, Roller

CONE = np.deg2rad(10.0)


@pytest.fixture(scope="module")
def robot():
    return Iiwa14()


@pytest.fixture(scope="module")
def roller():
    return Roller()


@pytest.fixture(scope="module")
def roller_robot(roller):
    return Iiwa14(payload=roller.payload)


Q_ROLL = np.array([0.0, 1.0, 0.0, -1.0, 0.0, 0.9, 0.0])


def _roller_target(robot, roller, q, cone=CONE):
    return IkTarget(robot.kinematics(q, roller.T_flange_tcp)[0], roller.T_flange_tcp, cone)


def _pose_error(robot, q, target):
    T = robot.kinematics(q, target.T_flange_tcp)[0]
    return np.linalg.norm(T[:3, 3] - target.T_base_target[:3, 3]), T


def test_random_reachable_poses_are_solved_from_other_starts(robot):
    rng = np.random.default_rng(10)
    ik = ConstrainedIk(robot, seed=11)
    Q = robot.random_configurations(rng, 60)
    Q0 = robot.random_configurations(rng, 60)
    for q, q0 in zip(Q, Q0, strict=True):
        target = IkTarget(robot.fk(q))
        res = ik.solve(target, q0)
        assert res.success, res.violations
        assert robot.limits.contains(res.q)
        T = robot.fk(res.q)
        assert np.linalg.norm(T[:3, 3] - target.T_base_target[:3, 3]) <= 1e-5
        R_err = T[:3, :3].T @ target.T_base_target[:3, :3]
        assert np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)) <= 1e-4


def test_joint_limits_are_never_exceeded_and_bind(robot):
    # Joint 4 may not bend past 0.3 rad: a pose that needs a deeply bent elbow is out of reach.
    lim = robot.limits
    q_max = lim.q_max.copy()
    q_min = lim.q_min.copy()
    q_min[3], q_max[3] = -0.3, 0.3
    narrow = Iiwa14(limits=JointLimits(q_min, q_max, lim.qd_max, lim.tau_max))
    target = IkTarget(robot.fk(np.array([0.0, 0.5, 0.0, -1.9, 0.0, 0.5, 0.0])))
    res = ConstrainedIk(narrow, IkSettings(max_restarts=4)).solve(target, np.zeros(7) + 3.5)
    assert not res.success
    assert res.failed in (Constraint.POSITION, Constraint.ORIENTATION)
    assert narrow.limits.contains(res.q)
    assert np.isclose(abs(res.q[3]), 0.3)  # the elbow stops at its limit
    with pytest.raises(LayupError):
        IkResult(True, res.q, res.violations, 1, 0, 0.0, 0.0, 0.0)


def test_one_axis_tolerance_cone_binds_and_keeps_y_exact(roller_robot, roller):
    T0 = roller_robot.kinematics(Q_ROLL, roller.T_flange_tcp)[0]
    T30 = T0.copy()
    T30[:3, :3] = T0[:3, :3] @ rot_y(np.deg2rad(30.0))  # same y axis, z turned 30 degrees
    wide = IkTarget(T30, roller.T_flange_tcp, np.deg2rad(45.0))
    res = ConstrainedIk(roller_robot).solve(wide, Q_ROLL)
    assert res.success and res.iterations == 0  # inside the cone already
    narrow = IkTarget(T30, roller.T_flange_tcp, CONE)
    ik = ConstrainedIk(roller_robot)
    (v,) = ik.check(Q_ROLL, narrow)
    assert v.constraint is Constraint.TOLERANCE_CONE
    assert np.isclose(v.amount, np.deg2rad(20.0))
    res = ik.solve(narrow, Q_ROLL)
    assert res.success
    _, T = _pose_error(roller_robot, res.q, narrow)
    assert angle_between(T[:3, 2], T30[:3, 2]) <= CONE + 1e-9
    assert angle_between(T[:3, 1], T30[:3, 1]) <= 1e-4


def test_singularity_constraint_moves_the_arm_to_higher_manipulability(robot):
    q = np.array([0.0, 0.8, 0.0, -1.2, 0.0, 0.0, 0.0])
    target = IkTarget(robot.fk(q))
    sigma0 = robot.manipulability(q)
    res = ConstrainedIk(robot, IkSettings(min_manipulability=sigma0 * 1.3)).solve(target, q)
    assert res.success
    assert res.manipulability >= sigma0 * 1.3
    # At the edge of the workspace no configuration is well conditioned.
    q_edge = np.array([0.0, 0.05, 0.0, -0.05, 0.0, 0.05, 0.0])
    res = ConstrainedIk(robot, IkSettings(min_manipulability=0.02, max_restarts=3)).solve(
        IkTarget(robot.fk(q_edge)), q_edge
    )
    assert res.failed is Constraint.SINGULARITY and res.violation > 0.0


def test_continuity_keeps_the_solution_near_the_previous_waypoint(robot):
    rng = np.random.default_rng(12)
    q_prev = np.array([0.4, 0.7, -0.3, -1.3, 0.5, 0.9, -0.2])
    q_next = q_prev + 0.02
    target = IkTarget(robot.fk(q_next))
    far = robot.random_configurations(rng, 1)[0]
    settings = IkSettings(max_joint_step_rad=0.2, min_jacobian_correlation=0.95)
    ik = ConstrainedIk(robot, settings, seed=3)
    free = ConstrainedIk(robot, settings, seed=3).solve(target, far)
    assert free.success and np.abs(free.q - q_prev).max() > 0.2  # another IK branch
    (v,) = ik.check(free.q, target, q_prev=q_prev)
    assert v.constraint is Constraint.CONTINUITY
    res = ik.solve(target, far, q_prev=q_prev)
    assert res.success
    assert np.abs(res.q - q_prev).max() <= 0.2
    assert not ik.check(res.q, target, q_prev=q_prev)


def test_transition_velocity_of_eq9(roller_robot, roller):
    q_b = Q_ROLL + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    target = _roller_target(roller_robot, roller, q_b)
    ik = ConstrainedIk(roller_robot)
    ok = ik.solve(target, Q_ROLL, q_prev=Q_ROLL, transition_time_s=1.0)
    assert ok.success
    res = ik.solve(target, Q_ROLL, q_prev=Q_ROLL, transition_time_s=0.05)
    assert res.failed is Constraint.TRANSITION
    need = np.max(np.abs(res.q - Q_ROLL) / roller_robot.limits.qd_max)
    assert np.isclose(res.violation, need - 0.05)


def test_instantaneous_velocity(roller_robot, roller):
    target = _roller_target(roller_robot, roller, Q_ROLL)
    ik = ConstrainedIk(roller_robot)
    slow = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert ik.solve(target, Q_ROLL, twist=slow).success
    res = ik.solve(target, Q_ROLL, twist=60.0 * slow)
    assert res.failed is Constraint.VELOCITY and res.violation > 0.0

    def speed_ratio(q, twist):
        J = roller_robot.jacobian(q, roller.T_flange_tcp)
        return np.max(np.abs(np.linalg.pinv(J) @ twist) / roller_robot.limits.qd_max)

    # 8 % beyond a joint speed limit at the start: the redundancy finds a configuration within.
    along_x = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    twist = 1.08 / speed_ratio(Q_ROLL, along_x) * along_x
    res = ik.solve(target, Q_ROLL, twist=twist)
    assert res.success and speed_ratio(res.q, twist) <= 1.0


def test_force_constraint_binds_and_reports(roller_robot, roller):
    target = _roller_target(roller_robot, roller, Q_ROLL)

    def torque_ratio(q, f):
        T, J = roller_robot.kinematics(q, roller.T_flange_tcp)
        tau = roller_robot.gravity_torques(q) + J[:3].T @ (f * T[:3, 2])
        return np.max(np.abs(tau) / roller_robot.limits.tau_max)

    assert ConstrainedIk(roller_robot, IkSettings(contact_force_n=25.0)).solve(
        target, Q_ROLL
    ).success
    # 560 N exceeds a torque limit at the start; the null space of the task fixes it.
    assert torque_ratio(Q_ROLL, 560.0) > 1.0
    res = ConstrainedIk(roller_robot, IkSettings(contact_force_n=560.0)).solve(target, Q_ROLL)
    assert res.success and torque_ratio(res.q, 560.0) <= 1.0
    assert _pose_error(roller_robot, res.q, target)[0] <= 1e-5
    res = ConstrainedIk(roller_robot, IkSettings(contact_force_n=3000.0, max_restarts=2)).solve(
        target, Q_ROLL
    )
    assert res.failed is Constraint.FORCE
    assert np.isclose(res.violation, torque_ratio(res.q, 3000.0) - 1.0)


def _gripper_ball_case():
    gripper = Gripper()
    robot = Iiwa14(payload=gripper.payload)
    spheres = SphereModel(robot, gripper)
    q = np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0])
    elbow = robot.fk_links(q)[4][:3, 3]
    ball = Ball(elbow + np.array([0.0, 0.0, 0.12]), 0.06)  # sits on the elbow
    target = IkTarget(robot.kinematics(q, gripper.T_flange_tcp)[0], gripper.T_flange_tcp)
    return robot, spheres, ball, target, q


def test_collision_constraint_binds_in_sequence_3_and_is_only_checked_in_sequence_2():
    robot, spheres, ball, target, q = _gripper_ball_case()
    settings = IkSettings(clearance_m=0.01)
    assert spheres.clearance(q, ball, np.eye(4)).min() < 0.0
    seq3 = ConstrainedIk(robot, settings, spheres, ball, np.eye(4))
    res = seq3.solve(target, q)
    assert res.success
    assert spheres.clearance(res.q, ball, np.eye(4)).min() >= 0.01
    assert _pose_error(robot, res.q, target)[0] <= 1e-5
    seq2 = ConstrainedIk(
        robot, settings, spheres, ball, np.eye(4), sequence=ConstraintSequence.ALL_BUT_COLLISION
    )
    res2 = seq2.solve(target, q)
    assert res2.failed is Constraint.COLLISION
    assert np.isclose(res2.violation, 0.01 - spheres.clearance(q, ball, np.eye(4)).min())
    seq1 = ConstrainedIk(
        robot, settings, spheres, ball, np.eye(4), sequence=ConstraintSequence.ALL_AT_ONCE
    )
    assert seq1.solve(target, q).success


def test_collision_of_the_roller_with_a_mold_is_reported(roller_robot, roller):
    spheres = SphereModel(roller_robot, roller)
    target = _roller_target(roller_robot, roller, Q_ROLL)
    T_mold_base = np.eye(4)
    # A convex mold touching the roller at the contact (the TCP z axis points into it): the
    # roller rests on it, nothing else comes close.
    z, p = target.T_base_target[:3, 2], target.T_base_target[:3, 3]
    mold = Ball(p + 0.3 * z, 0.3)
    ik = ConstrainedIk(roller_robot, IkSettings(), spheres, mold, T_mold_base)
    assert ik.solve(target, Q_ROLL).success
    # The same mold 3 cm thicker swallows the roller wherever it sits on the waypoint.
    thicker = Ball(p + 0.3 * z, 0.33)
    ik = ConstrainedIk(roller_robot, IkSettings(max_restarts=2), spheres, thicker, T_mold_base)
    res = ik.solve(target, Q_ROLL)
    assert res.failed is Constraint.COLLISION and res.violation > 0.0


def _line_path(robot, roller, n=15, spacing=0.005):
    T0 = robot.kinematics(Q_ROLL, roller.T_flange_tcp)[0]
    targets = []
    for i in range(n):
        T = T0.copy()
        T[:3, 3] += T0[:3, 0] * spacing * i  # roll along the TCP x axis
        targets.append(IkTarget(T, roller.T_flange_tcp, CONE))
    return targets


def test_solve_path_with_warm_starts(roller_robot, roller):
    targets = _line_path(roller_robot, roller)
    twists, dts = path_twists(targets, 0.05)
    assert np.allclose(dts[1:], 0.1) and dts[0] == 0.0
    assert np.allclose(np.linalg.norm(twists[:, :3], axis=1), 0.05)
    ik = ConstrainedIk(roller_robot, IkSettings(contact_force_n=25.0, min_manipulability=0.01))
    res = solve_path(ik, targets, Q_ROLL, speed_mps=0.05)
    assert res.success and res.first_failure is None and res.failed is None
    steps = np.abs(np.diff(res.q, axis=0)).max(axis=1)
    assert steps.max() < 0.05


def test_solve_path_reports_first_failing_waypoint(roller_robot, roller):
    targets = _line_path(roller_robot, roller, n=10)
    far = targets[6].T_base_target.copy()
    far[:3, 3] += [2.0, 0.0, 0.0]
    targets[6] = IkTarget(far, roller.T_flange_tcp, CONE)
    ik = ConstrainedIk(roller_robot, IkSettings(max_restarts=2))
    res = solve_path(ik, targets, Q_ROLL, speed_mps=0.05, max_failures=1)
    assert not res.success
    assert res.first_failure == 6 and len(res.results) == 7
    assert res.failed in (Constraint.POSITION, Constraint.TRANSITION)
    assert np.all(np.isnan(res.q[6:])) and not np.any(np.isnan(res.q[:6]))


def test_bad_requests_raise(robot):
    with pytest.raises(LayupError):
        IkTarget(np.zeros((4, 4)))
    with pytest.raises(LayupError):
        IkTarget(np.eye(4), cone_rad=2.0)
    with pytest.raises(LayupError):
        IkSettings(velocity_ratio=0.0)
    with pytest.raises(LayupError):
        ConstrainedIk(robot, field=HalfSpace([0, 0, 1], 0.0))
    with pytest.raises(LayupError):
        ConstrainedIk(robot).solve(IkTarget(np.eye(4)), np.zeros(7), transition_time_s=-1.0)
    with pytest.raises(LayupError):
        solve_path(ConstrainedIk(robot), [], np.zeros(7))
    assert make_transform(np.eye(3), np.zeros(3)).shape == (4, 4)


def test_gripper_against_an_analytic_wall_plane():
    gripper = Gripper()
    robot = Iiwa14(payload=gripper.payload)
    spheres = SphereModel(robot, gripper)
    wall = HalfSpace([-1.0, 0.0, 0.0], -0.9)  # solid for x >= 0.9 m
    ik = ConstrainedIk(robot, IkSettings(clearance_m=0.01), spheres, wall, np.eye(4), seed=4)
    q0 = np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.6, 0.0])

    def facing_wall(x):
        return IkTarget(make_transform(rot_y(np.pi / 2), np.array([x, 0.0, 0.5])),
                        gripper.T_flange_tcp)

    res = ik.solve(facing_wall(0.85), q0)
    assert res.success
    assert spheres.clearance(res.q, wall, np.eye(4)).min() >= 0.01
    res = ik.solve(facing_wall(0.90), q0)  # fingertips at the wall
    assert res.failed is Constraint.COLLISION and res.violation > 0.0
    assert res.position_error_m <= 1e-5


def test_solver_residual_jacobians_match_finite_differences(roller_robot, roller):
    """The analytic derivatives the solver descends on (pose, cone and constraint rows)."""
    from plans.robot.ik import _Flags

    q = Q_ROLL + np.array([0.1, -0.05, 0.2, 0.1, -0.1, 0.05, 0.1])
    q_prev = q - 0.3
    spheres = SphereModel(roller_robot, roller)
    z, p = roller_robot.kinematics(q, roller.T_flange_tcp)[0][:3, 2:4].T
    settings = IkSettings(
        min_manipulability=0.5,  # every penalty is active at q
        min_jacobian_correlation=0.9999,
        max_joint_step_rad=0.1,
        contact_force_n=2000.0,
        velocity_ratio=0.01,
    )
    ik = ConstrainedIk(roller_robot, settings, spheres, Ball(p + 0.28 * z, 0.3), np.eye(4))
    ctx = ik._context(q_prev, np.array([0.2, 0.1, 0.0, 0.0, 0.3, 0.0]), None)
    flags = _Flags(True, True, True, True, True, 1.0)
    T_tilted = roller_robot.kinematics(q + 0.2, roller.T_flange_tcp)[0]
    for target in (
        IkTarget(T_tilted, roller.T_flange_tcp),
        IkTarget(T_tilted, roller.T_flange_tcp, np.deg2rad(5.0)),
    ):
        r, Jr, h, G, _, _ = ik._residuals(target, q, ctx, flags)
        assert len(h) >= 5
        eps = 1e-7
        for i in range(7):
            e = np.zeros(7)
            e[i] = eps
            rp, _, hp, _, _, _ = ik._residuals(target, q + e, ctx, flags)
            rm, _, hm, _, _, _ = ik._residuals(target, q - e, ctx, flags)
            assert np.allclose((rp - rm) / (2 * eps), Jr[:, i], atol=1e-6)
            assert np.allclose((hp - hm) / (2 * eps), G[:, i], rtol=1e-4, atol=1e-4)


class _Cylinder:
    """A cylinder of radius r along the mold y axis, |y| <= half_length."""

    def __init__(self, r, half_length):
        self.r, self.h = r, half_length

    def distance(self, p):
        radial = np.maximum(np.hypot(p[:, 0], p[:, 2]) - self.r, 0.0)
        return np.hypot(radial, np.maximum(np.abs(p[:, 1]) - self.h, 0.0))


@pytest.mark.parametrize("sequence", list(ConstraintSequence))
def test_roller_path_over_a_cylinder_with_tcp_assignment(roller_robot, roller, sequence):
    from plans.robot.se3 import invert, translation
    from plans.robot.tcp_assignment import assign_tcps

    radius = 0.15
    mold = _Cylinder(radius, 0.2)
    T_wp = []
    for a in np.deg2rad(np.linspace(-40.0, 40.0, 41)):
        n = np.array([np.sin(a), 0.0, np.cos(a)])
        z, y = -n, np.array([0.0, 1.0, 0.0])  # press into the surface, axle along y
        T_wp.append(make_transform(np.column_stack([np.cross(y, z), y, z]), radius * n))
    T_wp = np.array(T_wp)
    theta, candidates = roller.tcp_candidates()
    tcps = assign_tcps(T_wp, candidates, field=mold, tool_spheres=roller.spheres(),
                       clearance_m=0.005)
    assert tcps.collision_free
    # Contacting the roller off its bottom keeps the flange within 5 degrees of vertical.
    tilt = angle_between(tcps.T_mold_flange[:, :3, 2], np.array([0.0, 0.0, -1.0]))
    assert tilt.max() <= np.deg2rad(5.0) + 1e-9
    T_mold_base = translation(0.0, -0.6, -0.1)
    targets = [
        IkTarget(invert(T_mold_base) @ T, tcp, CONE)
        for T, tcp in zip(T_wp, tcps.T_flange_tcp, strict=True)
    ]
    spheres = SphereModel(roller_robot, roller)
    settings = IkSettings(contact_force_n=25.0, min_manipulability=0.01)
    ik = ConstrainedIk(roller_robot, settings, spheres, mold, T_mold_base, sequence=sequence)
    q0 = np.array([np.pi / 2, 0.5, 0.0, -1.4, 0.0, 1.0, 0.0])
    res = solve_path(ik, targets, q0, speed_mps=0.04)
    assert res.success, res.results[res.first_failure].violations
    assert all(spheres.clearance(q, mold, T_mold_base).min() >= -1e-9 for q in res.q)


def test_equivalent_configurations_keep_the_flange_pose_within_limits(robot):
    from plans.robot.ik import equivalent_configurations

    lim = robot.limits
    for q in robot.random_configurations(np.random.default_rng(3), 4):
        others = equivalent_configurations(q, lim.q_min, lim.q_max)
        assert others
        for x in others:
            assert lim.contains(x)
            assert np.abs(robot.fk(x) - robot.fk(q)).max() < 1e-9
            assert np.abs(x - q).max() > 1.0


def test_unjamming_flips_turn_the_jammed_joint_away_from_its_limit(robot):
    from plans.robot.ik import unjamming_flips

    lim = robot.limits
    q = np.array([-2.1, 1.7, 1.4, 1.1, -1.57, 1.5, lim.q_max[6]])
    flips = unjamming_flips(q, q, lim.q_min, lim.q_max)
    assert flips and all(lim.q_max[6] - x[6] > 2.5 for x in flips)
    assert unjamming_flips(Q_ROLL, Q_ROLL, lim.q_min, lim.q_max) == []


def test_a_cold_solve_jammed_on_joint_7_restarts_from_the_wrist_flip():
    L = JointLimits.iiwa14()
    q_max = np.array(L.q_max)
    q_max[6] = np.deg2rad(100.0)
    robot = Iiwa14(limits=JointLimits(-q_max, q_max, L.qd_max, L.tau_max))
    target = IkTarget(robot.fk(np.array([0.3, 0.8, 0.2, -1.2, 0.4, 0.9, -1.0])))
    # The wrist-flipped family would need joint 7 at 123 deg: the descent jams at 100.
    guess = np.array([0.3, 0.8, 0.2, -1.2, 0.4 - np.pi, -0.9, 1.6])
    jammed = ConstrainedIk(robot, IkSettings(max_restarts=0)).solve(target, guess)
    assert not jammed.success and jammed.q[6] == pytest.approx(q_max[6])
    res = ConstrainedIk(robot, IkSettings(max_restarts=1)).solve(target, guess)
    assert res.success and res.restarts == 1


def test_aim_tilt_turns_the_first_aim_within_the_cone_only(roller):
    T = make_transform(np.eye(3), np.array([0.5, 0.0, 0.3]))
    t = IkTarget(T, roller.tcp(0.0), CONE, aim_tilt_rad=0.5 * CONE)
    assert angle_between(t.T_base_aim[:3, 2], T[:3, 2]) == pytest.approx(0.5 * CONE)
    np.testing.assert_allclose(t.T_base_aim[:3, 1], T[:3, 1], atol=1e-12)
    np.testing.assert_array_equal(IkTarget(T, roller.tcp(0.0), CONE).T_base_aim, T)
    with pytest.raises(LayupError):
        IkTarget(T, roller.tcp(0.0), CONE, aim_tilt_rad=2.0 * CONE)
    with pytest.raises(LayupError):
        IkTarget(T, aim_tilt_rad=0.1)
