"""The Robot contract: every Robot implementation must pass these tests.

Subclass ``RobotContract`` in a test module and provide a ``make_robot`` fixture returning a
factory ``make_robot(limits=None) -> Robot`` (unconfigured) and a ``controller_impedance``
fixture returning ``controller_impedance(robot) -> (stiffness (3,), force) | None``: the
impedance the controller itself runs (read from the device or its emulator, never from the
driver). Set ``position_tolerance_rad`` to what the implementation tracks to.
"""

from __future__ import annotations

import numpy as np
import pytest

from cell.hal import (
    CommandRejected,
    HalError,
    ImpedanceCommand,
    JointTrajectory,
    LifecycleError,
    LimitViolation,
    MotionStatus,
    Robot,
    RobotLimits,
    State,
    Wrench,
    iiwa14_datasheet_limits,
)


def cosine_move(q0: np.ndarray, dq: np.ndarray, duration_s: float, n: int = 21) -> JointTrajectory:
    """A rest-to-rest move from q0 by dq, with a cosine speed profile."""
    t = np.linspace(0.0, duration_s, n)
    s = (1 - np.cos(np.pi * t / duration_s)) / 2
    sd = np.pi / (2 * duration_s) * np.sin(np.pi * t / duration_s)
    return JointTrajectory(t, q0 + np.outer(s, dq), np.outer(sd, dq))


class RobotContract:
    position_tolerance_rad = 1e-6

    @pytest.fixture
    def robot(self, make_robot):
        r = make_robot()
        yield r
        r.close()

    @pytest.fixture
    def active(self, robot):
        robot.configure()
        robot.activate()
        return robot

    def q(self, robot: Robot) -> np.ndarray:
        return robot.joint_state().positions_rad.copy()

    # -- lifecycle -----------------------------------------------------------------------

    def test_starts_unconfigured_and_refuses_everything(self, robot):
        assert robot.state is State.UNCONFIGURED
        with pytest.raises(LifecycleError, match="configure"):
            robot.joint_state()

    def test_inactive_refuses_motion_but_reports_state(self, robot):
        robot.configure()
        assert robot.state is State.INACTIVE
        q0 = self.q(robot)
        with pytest.raises(LifecycleError, match="activate"):
            robot.execute(cosine_move(q0, np.full(7, 0.05), 0.5))
        with pytest.raises(LifecycleError):
            robot.set_impedance(ImpedanceCommand(np.full(3, 2000.0), 20.0))
        np.testing.assert_allclose(self.q(robot), q0, atol=self.position_tolerance_rad)

    def test_executes_a_trajectory_when_active(self, active):
        q0 = self.q(active)
        dq = np.array([0.1, -0.05, 0.1, 0.05, -0.1, 0.05, 0.1])
        active.execute(cosine_move(q0, dq, 0.5))
        np.testing.assert_allclose(self.q(active), q0 + dq, atol=self.position_tolerance_rad)

    def test_deactivate_then_motion_is_refused(self, active):
        active.deactivate()
        q0 = self.q(active)
        with pytest.raises(LifecycleError):
            active.execute(cosine_move(q0, np.full(7, 0.05), 0.5))

    def test_close_is_idempotent_and_final(self, active):
        active.close()
        active.close()
        assert active.state is State.CLOSED
        with pytest.raises(LifecycleError, match="closed"):
            active.joint_state()

    def test_context_manager_activates_and_closes_on_error(self, make_robot):
        r = make_robot()
        with pytest.raises(RuntimeError), r:
            assert r.state is State.ACTIVE
            raise RuntimeError("boom")
        assert r.state is State.CLOSED

    def test_in_error_refuses_motion_but_can_still_stop(self, active):
        active._enter_error(HalError("injected fault"))
        assert active.state is State.ERROR
        q0 = self.q_unchecked(active)
        with pytest.raises(LifecycleError, match="in error"):
            active.execute(cosine_move(q0, np.full(7, 0.05), 0.5))
        with pytest.raises(LifecycleError, match="recover"):
            active.set_impedance(ImpedanceCommand(np.full(3, 2000.0), 20.0))
        active.stop()

    def q_unchecked(self, robot: Robot) -> np.ndarray:
        return robot._joint_state().positions_rad.copy()

    def test_stop_while_inactive_is_allowed_and_moves_nothing(self, active):
        # Braking while moving and stopping at rest when active: the stop tests below.
        q0 = self.q(active)
        active.deactivate()
        active.stop()
        assert active.state is State.INACTIVE
        self.let_time_pass(active, 0.2)
        np.testing.assert_allclose(self.q(active), q0, atol=self.position_tolerance_rad)
        assert not active.motion_status().moving

    # -- limits, refused before motion -----------------------------------------------------

    def test_refuses_position_beyond_joint_range(self, active):
        q0 = self.q(active)
        dq = np.zeros(7)
        dq[3] = active.limits.joint_upper_rad[3] - q0[3] + 0.05
        with pytest.raises(LimitViolation, match="joint 4 position"):
            active.execute(cosine_move(q0, dq, 30.0))
        np.testing.assert_allclose(self.q(active), q0, atol=self.position_tolerance_rad)

    def test_refuses_speed_beyond_limit(self, active):
        q0 = self.q(active)
        dq = np.zeros(7)
        dq[5] = 0.3  # 0.3 rad in 0.1 s peaks at 4.7 rad/s; joint 6 allows 2.36 rad/s
        with pytest.raises(LimitViolation, match="joint 6 speed"):
            active.execute(cosine_move(q0, dq, 0.1))
        np.testing.assert_allclose(self.q(active), q0, atol=self.position_tolerance_rad)

    def test_refuses_interpolation_overshoot_between_valid_samples(self, active):
        # Both samples are in range and at rest... but the commanded velocity at the first
        # sample makes the cubic between them leave the joint range.
        lim = active.limits
        q0 = self.q(active)
        q1 = q0.copy()
        q0[0] = q1[0] = lim.joint_upper_rad[0] - 0.01
        traj = JointTrajectory([0.0, 1.0], [q0, q1], [np.r_[1.0, np.zeros(6)], np.zeros(7)])
        with pytest.raises(LimitViolation, match="joint 1 position"):
            active.check_trajectory(traj)

    def test_refuses_feed_forward_torque_beyond_limit(self, active):
        q0 = self.q(active)
        traj = cosine_move(q0, np.zeros(7), 1.0, n=3)
        efforts = np.zeros((3, 7))
        efforts[1, 6] = 41.0  # joint 7 allows 40 N m
        bad = JointTrajectory(traj.times_s, traj.positions_rad, traj.velocities_rad_s, efforts)
        with pytest.raises(LimitViolation, match="joint 7 feed-forward torque"):
            active.execute(bad)

    def test_refuses_leaving_the_workspace(self, make_robot):
        base = iiwa14_datasheet_limits()
        tight = RobotLimits(
            base.joint_lower_rad,
            base.joint_upper_rad,
            base.max_speed_rad_s,
            base.max_torque_nm,
            workspace_lower_m=[-1.0, -1.0, 0.3],
            workspace_upper_m=[1.0, 1.0, 1.35],
        )
        with make_robot(limits=tight) as r:
            q0 = self.q(r)
            dq = np.zeros(7)
            dq[1] = 1.4  # tips the arm forward, bringing the flange down towards the table
            with pytest.raises(LimitViolation, match="outside the workspace"):
                r.execute(cosine_move(q0, dq, 10.0))
            np.testing.assert_allclose(self.q(r), q0, atol=self.position_tolerance_rad)

    def test_refuses_a_sparse_trajectory_that_dips_out_between_checked_points(self, make_robot):
        # One 30 s segment whose flange is lowest (0.273 m) between the points a fixed 8
        # sub-steps would check (lowest there: 0.281 m): the check must follow the joint motion
        # finely enough to see the dip below a 0.277 m floor.
        q0 = [1.37, -1.35, -0.72, 0.42, -1.29, 1.37, 0.84]
        q1 = [-1.14, -1.26, 0.18, 0.66, 1.39, -1.22, 1.16]
        traj = JointTrajectory([0.0, 30.0], [q0, q1], np.zeros((2, 7)))
        base = iiwa14_datasheet_limits()

        def with_floor(z_m):
            return RobotLimits(
                base.joint_lower_rad,
                base.joint_upper_rad,
                base.max_speed_rad_s,
                base.max_torque_nm,
                workspace_lower_m=[-1.0, -1.0, z_m],
                workspace_upper_m=[1.0, 1.0, 1.35],
            )

        with make_robot(limits=with_floor(0.27)) as r:
            r.check_trajectory(traj)  # clear of a floor just below the dip
        with make_robot(limits=with_floor(0.277)) as r:
            with pytest.raises(LimitViolation, match="outside the workspace"):
                r.check_trajectory(traj)

    def test_refuses_a_trajectory_that_does_not_start_here(self, active):
        q0 = self.q(active)
        start = q0 + np.r_[0.2, np.zeros(6)]
        with pytest.raises(LimitViolation, match="starts"):
            active.execute(cosine_move(start, np.full(7, 0.01), 1.0))
        np.testing.assert_allclose(self.q(active), q0, atol=self.position_tolerance_rad)

    # -- impedance -----------------------------------------------------------------------

    @pytest.mark.parametrize(
        ("stiffness", "force", "match"),
        [
            ([1000.0, 2000.0, 2000.0], 20.0, "stiffness"),
            ([2000.0, 2000.0, 3500.0], 20.0, "stiffness"),
            ([2000.0, 2000.0, 2000.0], 60.0, "contact force"),
        ],
    )
    def test_refuses_impedance_out_of_range(self, active, stiffness, force, match):
        with pytest.raises(LimitViolation, match=match):
            active.set_impedance(ImpedanceCommand(stiffness, force))
        assert active.impedance is None

    def test_impedance_reaches_the_controller_and_back(self, active, controller_impedance):
        assert controller_impedance(active) is None
        cmd = ImpedanceCommand([3000.0, 3000.0, 2000.0], 20.0)
        active.set_impedance(cmd)
        assert active.impedance is cmd
        stiffness, force = controller_impedance(active)
        np.testing.assert_allclose(stiffness, [3000.0, 3000.0, 2000.0])
        assert force == pytest.approx(20.0)
        active.set_impedance(None)
        assert active.impedance is None
        assert controller_impedance(active) is None

    # -- measurements --------------------------------------------------------------------

    def test_measurements_have_documented_shapes(self, active):
        s = active.joint_state()
        assert s.positions_rad.shape == (7,) and s.velocities_rad_s.shape == (7,)
        tau = active.joint_torques()
        assert tau.shape == (7,) and np.all(np.isfinite(tau))
        assert np.all(np.abs(tau) <= active.limits.max_torque_nm)
        w = active.external_wrench()
        assert isinstance(w, Wrench) and w.force_n.shape == (3,) and w.torque_nm.shape == (3,)

    def test_self_test_reports_the_joint_state(self, active):
        assert "deg" in active.self_test()

    # -- non-blocking motion and braking ---------------------------------------------------

    def let_time_pass(self, robot: Robot, seconds: float) -> None:
        """Advance the robot's clock by ``seconds`` (implementations override)."""
        raise NotImplementedError

    def test_start_returns_while_the_motion_runs(self, active):
        q0 = self.q(active)
        dq = np.array([0.2, -0.1, 0.2, 0.1, -0.2, 0.1, 0.2])
        assert active.motion_status() is MotionStatus.IDLE
        active.start(cosine_move(q0, dq, 1.0))
        assert active.motion_status() is MotionStatus.RUNNING
        self.let_time_pass(active, 0.5)
        q_mid = self.q(active)
        assert 0.2 < np.linalg.norm(q_mid - q0) / np.linalg.norm(dq) < 0.8
        assert active.wait() is MotionStatus.DONE
        np.testing.assert_allclose(self.q(active), q0 + dq, atol=self.position_tolerance_rad)

    def test_a_second_start_while_moving_is_refused(self, active):
        q0 = self.q(active)
        dq = np.full(7, 0.1)
        active.start(cosine_move(q0, dq, 1.0))
        with pytest.raises(CommandRejected, match="running"):
            active.start(cosine_move(q0, dq, 1.0))
        assert active.wait() is MotionStatus.DONE
        np.testing.assert_allclose(self.q(active), q0 + dq, atol=self.position_tolerance_rad)

    def test_stop_brakes_within_limits_and_holds(self, active):
        q0 = self.q(active)
        dq = np.array([0.6, -0.4, 0.6, 0.4, -0.6, 0.4, 0.6])
        active.start(cosine_move(q0, dq, 2.0))
        self.let_time_pass(active, 0.8)
        q_stop = self.q(active)
        active.stop()
        assert active.motion_status() is MotionStatus.STOPPING
        assert active.wait() is MotionStatus.STOPPED
        q_end = self.q(active)
        # It braked on along the way it was going, short of the trajectory's end, and it
        # travelled no further than braking at the limits allows from the speed it had.
        travelled = q_end - q_stop
        assert np.all(travelled * np.sign(dq) >= -self.position_tolerance_rad)
        assert np.linalg.norm(q_end - (q0 + dq)) > 0.1
        v = np.pi / 2 * np.abs(dq) / 2.0  # the cosine move's peak speed
        lim = active.limits
        bound = v**2 / (2 * lim.max_acc_rad_s2) + v * 2 * lim.max_acc_rad_s2 / lim.max_jerk_rad_s3
        assert np.all(np.abs(travelled) <= bound + 10 * self.position_tolerance_rad)
        np.testing.assert_allclose(active.joint_state().velocities_rad_s, 0.0, atol=0.01)
        # From where it stopped, the next motion starts without a jump.
        active.execute(cosine_move(q_end, -dq / 4, 1.0))
        np.testing.assert_allclose(self.q(active), q_end - dq / 4, atol=self.position_tolerance_rad)

    def test_stop_at_rest_keeps_the_position(self, active):
        q0 = self.q(active)
        active.stop()
        assert not active.motion_status().moving
        self.let_time_pass(active, 0.2)
        np.testing.assert_allclose(self.q(active), q0, atol=self.position_tolerance_rad)

    def test_contact_force_changes_under_impedance_without_stopping_a_motion(self, active):
        with pytest.raises(CommandRejected, match="impedance mode"):
            active.set_contact_force(10.0)
        active.set_impedance(ImpedanceCommand([3000.0, 3000.0, 2000.0], 20.0))
        q0 = active.commanded_position()
        active.start(cosine_move(q0, np.full(7, 0.05), 1.0))
        self.let_time_pass(active, 0.3)
        active.set_contact_force(15.0)
        assert active.impedance.contact_force_n == 15.0
        assert active.motion_status() is MotionStatus.RUNNING
        with pytest.raises(LimitViolation, match="contact force"):
            active.set_contact_force(100.0)
        assert active.impedance.contact_force_n == 15.0
        assert active.wait() is MotionStatus.DONE
