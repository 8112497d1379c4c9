"""The ``Robot`` interface: a 7-joint arm with timed joint trajectories and impedance control.

The public methods check lifecycle and every configured limit before anything moves, then call
the driver's hook; drivers implement the hooks and never re-implement the checks.
"""

from __future__ import annotations

import enum
from abc import abstractmethod
from collections.abc import Callable
from typing import ClassVar

import numpy as np

from cell.hal import kinematics
from cell.hal.braking import braking_trajectory
from cell.hal.device import Device, State
from cell.hal.errors import CommandRejected, HalError, InvalidValue, LimitViolation, MotionError
from cell.hal.limits import N_JOINTS, RobotLimits
from cell.hal.trajectory import ImpedanceCommand, JointState, JointTrajectory, Wrench
from plans.hermite import hermite as curve

#: Sub-steps per trajectory segment at which the interpolated motion is checked: the cubic
#: between samples can overshoot a bound that every sample respects.
CHECK_SUBSTEPS = 8
#: Largest joint motion between two checked points, rad: about 1 cm at the flange of an
#: outstretched arm, so that a sparse trajectory cannot cut through the workspace boundary
#: between checked points.
CHECK_STEP_RAD = 0.01
#: How far past a joint limit a trajectory may start or pass, rad: a plan may end exactly on
#: a limit, and a controller holds it within its in-position window (2e-4 rad), so the next
#: motion starts that little beyond it.
POSITION_ROUNDING_RAD = 2e-4
#: Bound on the checked points of one trajectory, so a check never takes seconds.
CHECK_MAX_POINTS = 200_000

#: A motion may take this much longer than planned before it is called failed (MoveIt's
#: ``allowed_execution_duration_scaling`` and ``allowed_goal_duration_margin``).
DURATION_SCALING = 1.1
DURATION_MARGIN_S = 0.5

FlangeKinematics = Callable[[np.ndarray], np.ndarray]


class MotionStatus(enum.Enum):
    """Where a robot's latest motion command stands.

    ``IDLE`` before any motion; ``RUNNING`` while a trajectory is followed (including the
    settling after its last sample); ``STOPPING`` while braking after :meth:`Robot.stop`;
    ``DONE`` at the trajectory's end and settled; ``STOPPED`` at rest after braking;
    ``SETTLE_FAILED`` when the arm did not come within its in-position window in time;
    ``FAULT`` when the device failed during the motion (its error says why).
    """

    IDLE = "idle"
    RUNNING = "running"
    STOPPING = "stopping"
    DONE = "done"
    STOPPED = "stopped"
    SETTLE_FAILED = "settle failed"
    FAULT = "fault"

    @property
    def moving(self) -> bool:
        """True while the arm is following a command (a trajectory or braking)."""
        return self in (MotionStatus.RUNNING, MotionStatus.STOPPING)


def hermite(traj: JointTrajectory, substeps: int = CHECK_SUBSTEPS) -> tuple[np.ndarray, ...]:
    """Sample the cubic Hermite interpolation of a trajectory densely.

    Args:
        traj: The trajectory.
        substeps: Points per segment (the end sample is added once).

    Returns:
        ``(t, q, qd)``: times (m,), positions (m, 7), velocities (m, 7), m = (n-1)*substeps+1.
    """
    t_k = traj.times_s
    s = np.linspace(0.0, 1.0, substeps, endpoint=False)
    t = np.append((t_k[:-1, None] + np.diff(t_k)[:, None] * s[None]).reshape(-1), t_k[-1])
    q, qd, _, _ = curve(t_k, traj.positions_rad, traj.velocities_rad_s, t)
    return t, q, qd


class Robot(Device):
    """A 7-joint arm.

    Args:
        name: Device name from the cell configuration.
        limits: The configured limits; every command is checked against them.
        flange_kinematics: Flange positions in the base frame for joint configurations
            (n, 7) -> (n, 3), used for the workspace check; the iiwa 14 by default.
        start_tolerance_rad: Largest gap between the robot's position and a trajectory's first
            sample; a larger gap would make the arm jump.
    """

    kind: ClassVar[str] = "robot"

    def __init__(
        self,
        name: str,
        *,
        limits: RobotLimits,
        flange_kinematics: FlangeKinematics = kinematics.flange_positions,
        start_tolerance_rad: float = 0.01,
    ) -> None:
        super().__init__(name)
        self.limits = limits
        self._flange_kinematics = flange_kinematics
        self.start_tolerance_rad = float(start_tolerance_rad)
        self._impedance: ImpedanceCommand | None = None
        self._planned_s = 0.0

    # -- commands ------------------------------------------------------------------------

    def start(self, trajectory: JointTrajectory) -> None:
        """Start a timed joint trajectory and return at once; :meth:`motion_status` follows it.

        Raises:
            LifecycleError: The robot is not active.
            CommandRejected: A motion is still running (stop it, or wait for it, first).
            LimitViolation: Some part of the motion would exceed a limit, or it does not
                start at the robot's position; nothing moved.
        """
        self._require_active("execute a trajectory")
        status = self._motion_status()
        if status.moving:
            raise CommandRejected(
                f"robot {self.name!r}: a motion is {status.value}; wait for it or stop() it "
                "before starting another"
            )
        self.check_trajectory(trajectory)
        q_now = self._held_position()
        gap = np.abs(trajectory.positions_rad[0] - q_now)
        if np.any(gap > self.start_tolerance_rad):
            j = int(np.argmax(gap))
            raise LimitViolation(
                f"robot {self.name!r}: trajectory starts {gap[j]:.4f} rad away from "
                f"joint {j + 1}'s position {q_now[j]:.4f} rad "
                f"(tolerance {self.start_tolerance_rad} rad); "
                "plan from the measured state; refused before motion"
            )
        self._log.info(
            "%s: starting %d samples over %.3f s",
            self.name,
            len(trajectory),
            trajectory.duration_s,
        )
        self._planned_s = trajectory.duration_s
        self._start(trajectory)

    def commanded_position(self) -> np.ndarray:
        """Where the controller holds the arm at rest, rad, shape (7,).

        In position control that is where the arm is (within its in-position window); under
        impedance control it is the spring's equilibrium posture, from which the measured
        position departs by design (the tool presses on, or yields to, what it touches). A
        new trajectory must start here (:meth:`start`), or the reference would jump.
        """
        self._require_connected("report its commanded position")
        return np.array(self._held_position())

    def motion_status(self) -> MotionStatus:
        """Where the latest motion stands (readable in any connected state)."""
        self._require_connected("report its motion")
        return self._motion_status()

    def wait(self, timeout_s: float | None = None) -> MotionStatus:
        """Wait until the motion ends; return ``DONE`` or ``STOPPED`` (or ``IDLE``).

        Args:
            timeout_s: Longest wait, s of the device's clock; by default 1.1 times the
                planned duration plus 0.5 s (braking included).

        Raises:
            MotionError: The arm did not settle in its in-position window, or the motion
                overran ``timeout_s`` (the arm is then braked to a stop).
            HalError: The device failed during the motion (the device's own error).
        """
        self._require_connected("wait for its motion")
        if timeout_s is None:
            timeout_s = DURATION_SCALING * self._planned_s + DURATION_MARGIN_S
        self._wait(float(timeout_s))
        status = self._motion_status()
        if status.moving:
            self.stop()
            raise MotionError(
                f"robot {self.name!r}: motion did not end within {timeout_s:.2f} s; braking"
            )
        if status is MotionStatus.SETTLE_FAILED:
            raise MotionError(
                f"robot {self.name!r}: did not settle at the trajectory's end "
                f"({self._settle_report()})"
            )
        if status is MotionStatus.FAULT:
            fault = self.fault
            raise fault if fault is not None else HalError(f"robot {self.name!r}: motion failed")
        return status

    def execute(self, trajectory: JointTrajectory) -> None:
        """Execute a timed joint trajectory, returning when it has finished and settled.

        :meth:`start` then :meth:`wait`, with their errors.
        """
        self.start(trajectory)
        self.wait()

    def set_impedance(self, command: ImpedanceCommand | None) -> None:
        """Enter Cartesian impedance mode with ``command``, or return to position mode (None).

        Raises:
            LifecycleError: The robot is not active.
            LimitViolation: Stiffness or contact force out of the configured range, or the
                force would need more joint torque than allowed; the mode did not change.
        """
        self._require_active("change its control mode")
        if command is not None:
            self.check_impedance(command)
        self._set_impedance(command)
        self._impedance = command
        self._log.info("%s: impedance %s", self.name, command)

    def set_contact_force(self, force_n: float) -> None:
        """Change the impedance mode's contact force, without disturbing a running motion.

        For a force loop around the impedance controller (the roller's force held at its
        set-point while the contact's stiffness and friction vary along a stroke).

        Raises:
            LifecycleError: The robot is not active.
            CommandRejected: The robot is not in impedance mode.
            LimitViolation: The force exceeds the configured bound; nothing changed.
        """
        self._require_active("change its contact force")
        if self._impedance is None:
            raise CommandRejected(f"robot {self.name!r}: a contact force needs impedance mode")
        command = ImpedanceCommand(self._impedance.stiffness_n_m, force_n)
        self.check_impedance(command)
        self._set_contact_force(command.contact_force_n)
        self._impedance = command

    @property
    def impedance(self) -> ImpedanceCommand | None:
        """The impedance command in force, or ``None`` in position mode."""
        return self._impedance

    def stop(self) -> None:
        """Brake to rest from the commanded state, jerk-limited; return at once (any thread).

        Allowed in error, since stopping is always safe. A moving arm brakes along the path it
        was on (:func:`cell.hal.braking.braking_trajectory`) and then holds where the braking
        ends; :meth:`wait` returns ``STOPPED`` when it is at rest. An arm at rest holds its
        commanded position.
        """
        self._expect(State.INACTIVE, State.ACTIVE, State.ERROR, action="stop")
        ref = self._commanded_state()
        brake = None if ref is None else braking_trajectory(*ref, self.limits)
        if brake is None:
            self._log.info("%s: stop at rest", self.name)
            self._stop()
            return
        self._log.info("%s: braking over %.3f s", self.name, brake.duration_s)
        self._planned_s = brake.duration_s
        try:
            self._brake(brake)
        except HalError:
            self._stop()  # the device refused the braking motion: hold at once instead
            raise

    # -- measurements --------------------------------------------------------------------

    def joint_state(self) -> JointState:
        """Measured joint positions and velocities."""
        self._require_connected("report its joint state")
        return self._joint_state()

    def joint_torques(self) -> np.ndarray:
        """Measured joint torques, N m, shape (7,)."""
        self._require_connected("report joint torques")
        tau = np.asarray(self._joint_torques(), dtype=float)
        if tau.shape != (N_JOINTS,):
            raise InvalidValue(f"driver returned torques of shape {tau.shape}, expected (7,)")
        return tau

    def external_wrench(self) -> Wrench:
        """External wrench on the tool, in the tool frame."""
        self._require_connected("report the tool wrench")
        return self._external_wrench()

    # -- checks (public so that planners can ask before commanding) ------------------------

    def check_trajectory(self, trajectory: JointTrajectory) -> None:
        """Raise :class:`LimitViolation` if any part of ``trajectory`` exceeds a limit."""
        lim = self.limits
        seg = np.max(np.abs(np.diff(trajectory.positions_rad, axis=0)))
        substeps = max(CHECK_SUBSTEPS, int(np.ceil(seg / CHECK_STEP_RAD)))
        substeps = min(substeps, max(CHECK_SUBSTEPS, CHECK_MAX_POINTS // (len(trajectory) - 1)))
        t, q, qd = hermite(trajectory, substeps)
        eps = POSITION_ROUNDING_RAD
        self._check_bounds("position", t, q, lim.joint_lower_rad - eps, lim.joint_upper_rad + eps,
                           "rad")  # fmt: skip
        # The interpolated speed may exceed the bound only by rounding.
        vmax = lim.max_speed_rad_s * (1 + 1e-6)
        self._check_bounds("speed", t, qd, -vmax, vmax, "rad/s")
        self._check_bounds(
            "commanded speed",
            trajectory.times_s,
            trajectory.velocities_rad_s,
            -lim.max_speed_rad_s,
            lim.max_speed_rad_s,
            "rad/s",
        )
        if trajectory.efforts_nm is not None:
            self._check_bounds(
                "feed-forward torque",
                trajectory.times_s,
                trajectory.efforts_nm,
                -lim.max_torque_nm,
                lim.max_torque_nm,
                "N m",
            )
        p = np.asarray(self._flange_kinematics(q))
        outside = np.any((p < lim.workspace_lower_m) | (p > lim.workspace_upper_m), axis=1)
        if np.any(outside):
            i = int(np.argmax(outside))
            raise LimitViolation(
                f"robot {self.name!r}: at t={t[i]:.3f} s the flange would be at "
                f"{np.round(p[i], 3).tolist()} m (base frame), outside the workspace "
                f"{lim.workspace_lower_m.tolist()} .. {lim.workspace_upper_m.tolist()} m; "
                "refused before motion"
            )

    def check_impedance(self, command: ImpedanceCommand) -> None:
        """Raise :class:`LimitViolation` if ``command`` exceeds a limit at the current pose."""
        lim = self.limits
        k = command.stiffness_n_m
        if np.any(k < lim.stiffness_min_n_m) or np.any(k > lim.stiffness_max_n_m):
            raise LimitViolation(
                f"robot {self.name!r}: stiffness {k.tolist()} N/m is outside "
                f"[{lim.stiffness_min_n_m:g}, {lim.stiffness_max_n_m:g}] N/m per axis; refused"
            )
        if command.contact_force_n > lim.max_contact_force_n:
            raise LimitViolation(
                f"robot {self.name!r}: contact force {command.contact_force_n:g} N exceeds "
                f"{lim.max_contact_force_n:g} N; refused"
            )
        # Bound |J^T f| by the column norms: the force direction is the tool's z axis, whose
        # orientation the guard does not model, so it takes the worst direction.
        q = self._joint_state().positions_rad
        jac = kinematics.position_jacobian(q)
        tau = np.linalg.norm(jac, axis=0) * command.contact_force_n
        over = tau > lim.max_torque_nm
        if np.any(over):
            j = int(np.argmax(over))
            raise LimitViolation(
                f"robot {self.name!r}: a {command.contact_force_n:g} N contact force may need "
                f"{tau[j]:.1f} N m on joint {j + 1} (limit {lim.max_torque_nm[j]:g} N m); refused"
            )

    def _check_bounds(
        self,
        what: str,
        t: np.ndarray,
        values: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        unit: str,
    ) -> None:
        bad = (values < lower) | (values > upper)
        if not np.any(bad):
            return
        i, j = np.argwhere(bad)[0]
        raise LimitViolation(
            f"robot {self.name!r}: joint {j + 1} {what} {values[i, j]:.4f} {unit} at "
            f"t={t[i]:.3f} s is outside [{lower[j]:.4f}, {upper[j]:.4f}] {unit}; "
            "refused before motion"
        )

    def _self_test(self) -> str:
        state = self._joint_state()
        tau = np.asarray(self._joint_torques(), dtype=float)
        q = state.positions_rad
        lim = self.limits
        outside = np.flatnonzero((q < lim.joint_lower_rad) | (q > lim.joint_upper_rad))
        if outside.size:
            raise LimitViolation(
                f"robot {self.name!r}: joint {int(outside[0]) + 1} is at "
                f"{np.degrees(q[outside[0]]):.1f} deg, outside its configured range"
            )
        return (
            f"q = {np.round(np.degrees(q), 1).tolist()} deg, "
            f"max |torque| {np.max(np.abs(tau)):.1f} N m"
        )

    # -- hooks ---------------------------------------------------------------------------

    @abstractmethod
    def _joint_state(self) -> JointState:
        """Read the joint state from the device."""

    @abstractmethod
    def _start(self, trajectory: JointTrajectory) -> None:
        """Begin following an already-checked trajectory; return at once."""

    @abstractmethod
    def _motion_status(self) -> MotionStatus:
        """Report where the latest motion stands (settling counts as running)."""

    @abstractmethod
    def _commanded_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The reference being followed now: ``(q, qd, qdd)``, or ``None`` when not moving."""

    @abstractmethod
    def _brake(self, trajectory: JointTrajectory) -> None:
        """Replace the running reference at once by a braking trajectory from its state."""

    @abstractmethod
    def _wait(self, timeout_s: float) -> None:
        """Return when the motion is no longer moving, or after ``timeout_s`` device seconds."""

    def _set_contact_force(self, force_n: float) -> None:
        """Set the contact force of the impedance mode in force (already checked).

        By default by switching to the same impedance with the new force; drivers whose
        mode switch disturbs a running motion override this.
        """
        assert self._impedance is not None
        self._set_impedance(ImpedanceCommand(self._impedance.stiffness_n_m, force_n))

    def _held_position(self) -> np.ndarray:
        """The position the controller holds; by default the measured one.

        Drivers whose impedance mode holds an equilibrium away from it override this.
        """
        return self._joint_state().positions_rad

    def _settle_report(self) -> str:
        """How far the arm is from where it should have settled (for the error message)."""
        return "outside its in-position window"

    @abstractmethod
    def _set_impedance(self, command: ImpedanceCommand | None) -> None:
        """Switch the controller to an already-checked impedance command, or to position mode."""

    @abstractmethod
    def _joint_torques(self) -> np.ndarray:
        """Read measured joint torques, N m, shape (7,)."""

    @abstractmethod
    def _external_wrench(self) -> Wrench:
        """Read the external tool wrench, in the tool frame."""

    @abstractmethod
    def _stop(self) -> None:
        """Hold the commanded position (the arm is at rest, or a braking motion failed)."""
