"""``pybullet.gripper``: emulated fingers and air jet acting on the emulated ply.

Implements only the Gripper hooks on ``sim.World``; limits and lifecycle stay in ``cell.hal``.
"""

from __future__ import annotations

from cell.hal.gripper import Gripper, GripState
from cell.hal.limits import GripperLimits
from drivers.pybullet.base import SimDevice
from sim.world import World


class PyBulletGripper(SimDevice, Gripper):
    """A two-finger gripper in the emulated cell.

    Args:
        name: Device name (the gripper's name in the world).
        limits: Air-pulse and motion-time bounds.
        world: The shared emulated world (the process default if None).
        mounted_on: The robot (arm) carrying it, as the cell configuration's ``mounted_on``
            names it; the cell passes it in.
        finger_time_s: Time the fingers take to open or close, s of emulator time.
    """

    def __init__(
        self,
        name: str,
        *,
        limits: GripperLimits | None = None,
        world: World | None = None,
        mounted_on: str | None = None,
        finger_time_s: float = 0.25,
    ) -> None:
        super().__init__(name, limits=limits)
        self._world_arg = world
        self.world = None
        self.mounted_on = mounted_on
        self.finger_time_s = min(float(finger_time_s), self.limits.motion_timeout_s)

    def _on_configure(self) -> None:
        world = self._attach()
        with world.lock:
            g = world.grippers.get(self.name)
            if g is None:
                world.add_gripper(self.name, self.mounted_on)
            elif g.mounted_on is None:
                g.mounted_on = self.mounted_on

    def _on_shutdown(self) -> None:
        pass

    def _open_fingers(self) -> GripState:
        world = self._answer()
        with world.lock:
            world.open_gripper(self.name)
            world.run(self.finger_time_s)
            return self._grip_state()

    def _close_fingers(self) -> GripState:
        world = self._answer()
        with world.lock:
            world.run(self.finger_time_s)
            world.grasp(self.name)
            return self._grip_state()

    def _grip_state(self) -> GripState:
        world = self._answer()
        g = world.grippers[self.name]
        if not g.closed:
            return GripState.OPEN
        return GripState.HOLDING if g.holding else GripState.CLOSED_EMPTY

    def _air_pulse(self, duration_s: float) -> None:
        world = self._answer()
        world.air_pulse(self.name, duration_s)
