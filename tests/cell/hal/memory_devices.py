"""In-memory reference implementations of every HAL interface, for the contract suites only.

They do what an ideal device would do, instantly, and record every hook call so tests can tell
that a refused command never reached the device. Not a driver: never registered or shipped.
"""

from __future__ import annotations

import numpy as np

from cell.hal.camera import CameraIntrinsics, DepthCamera
from cell.hal.gripper import Gripper, GripState
from cell.hal.heater import Heater
from cell.hal.limits import GripperLimits, HeaterLimits, RobotLimits, iiwa14_datasheet_limits
from cell.hal.robot import Robot, hermite
from cell.hal.trajectory import ImpedanceCommand, JointState, JointTrajectory, Wrench


class MemoryRobot(Robot):
    """A robot that is exactly where it was told to be."""

    def __init__(
        self,
        name: str,
        *,
        limits: RobotLimits | None = None,
        q0_rad: list[float] | None = None,
        T_world_robot: np.ndarray | None = None,
    ) -> None:
        super().__init__(name, limits=limits or iiwa14_datasheet_limits())
        self.q = np.array(q0_rad if q0_rad is not None else [0.0, 0.5, 0.0, -1.0, 0.0, 0.8, 0.0])
        self.qd = np.zeros(7)
        self.calls: list[str] = []
        self.T_world_robot = T_world_robot
        self.connected = False

    def _on_configure(self) -> None:
        self.connected = True

    def _on_shutdown(self) -> None:
        self.connected = False

    def _joint_state(self) -> JointState:
        return JointState(self.q.copy(), self.qd.copy())

    def _execute(self, trajectory: JointTrajectory) -> None:
        self.calls.append("execute")
        _, q, _ = hermite(trajectory)
        self.q = q[-1].copy()
        self.qd = trajectory.velocities_rad_s[-1].copy()

    def _set_impedance(self, command: ImpedanceCommand | None) -> None:
        self.calls.append("impedance")

    def _joint_torques(self) -> np.ndarray:
        # Gravity-like load on the shoulder, so that the contract can check shape and sign.
        return np.array([0.0, 40.0 * np.sin(self.q[1]), 0.0, 10.0, 0.0, 1.0, 0.0])

    def _external_wrench(self) -> Wrench:
        f = self.impedance.contact_force_n if self.impedance is not None else 0.0
        return Wrench(np.array([0.0, 0.0, f]), np.zeros(3))

    def _stop(self) -> None:
        self.calls.append("stop")
        self.qd = np.zeros(7)


class MemoryCamera(DepthCamera):
    """A camera looking at a flat floor at a fixed distance, with a band of dropouts."""

    def __init__(
        self,
        name: str,
        *,
        intrinsics: CameraIntrinsics | None = None,
        T_world_camera: np.ndarray | None = None,
        distance_m: float = 1.2,
    ) -> None:
        if T_world_camera is None:
            T_world_camera = np.diag([1.0, -1.0, -1.0, 1.0])
            T_world_camera[2, 3] = distance_m
        super().__init__(
            name,
            intrinsics=intrinsics or CameraIntrinsics.from_fov(64, 48, 65.0),
            T_world_camera=T_world_camera,
        )
        self.distance_m = distance_m
        self.frames = 0

    def _on_configure(self) -> None:
        pass

    def _on_shutdown(self) -> None:
        pass

    def _capture(self) -> tuple[np.ndarray, float]:
        self.frames += 1
        depth = np.full((self.intrinsics.height, self.intrinsics.width), self.distance_m)
        depth[:2, :] = 0.0  # dropouts: no return from these rows
        return depth.astype(np.float32), float(self.frames)


class MemoryGripper(Gripper):
    """Fingers that move instantly; ``object_present`` decides whether closing holds."""

    def __init__(self, name: str, *, limits: GripperLimits | None = None) -> None:
        super().__init__(name, limits=limits)
        self.fingers = GripState.OPEN
        self.object_present = False
        self.pulses: list[float] = []

    def _on_configure(self) -> None:
        pass

    def _on_shutdown(self) -> None:
        pass

    def _open_fingers(self) -> GripState:
        self.fingers = GripState.OPEN
        return self.fingers

    def _close_fingers(self) -> GripState:
        self.fingers = GripState.HOLDING if self.object_present else GripState.CLOSED_EMPTY
        return self.fingers

    def _grip_state(self) -> GripState:
        return self.fingers

    def _air_pulse(self, duration_s: float) -> None:
        self.pulses.append(duration_s)


class MemoryHeater(Heater):
    """A heater whose air is at the set-point the moment it is switched on."""

    def __init__(self, name: str, *, limits: HeaterLimits | None = None) -> None:
        super().__init__(name, limits=limits)
        self.ambient_c = 21.0
        self.setpoint = 21.0
        self.on = False

    def _on_configure(self) -> None:
        pass

    def _on_shutdown(self) -> None:
        pass

    def _set_setpoint(self, temperature_c: float) -> None:
        self.setpoint = temperature_c

    def _enable(self, on: bool) -> None:
        self.on = on

    def _temperature_c(self) -> float:
        return self.setpoint if self.on else self.ambient_c

    def _setpoint_c(self) -> float:
        return self.setpoint

    def _is_enabled(self) -> bool:
        return self.on
