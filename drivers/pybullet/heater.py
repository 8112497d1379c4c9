"""``pybullet.heater``: the emulated hot-air nozzle (first-order air temperature on sim time).

Implements only the Heater hooks on ``sim.World``; limits and lifecycle stay in ``cell.hal``.
"""

from __future__ import annotations

from cell.hal.heater import Heater
from cell.hal.limits import HeaterLimits
from drivers.pybullet.base import SimDevice
from sim.heater import HeaterModel
from sim.world import World


class PyBulletHeater(SimDevice, Heater):
    """A hot-air heater in the emulated cell; its air follows the emulator clock.

    Args:
        name: Device name (the heater's name in the world).
        limits: Set-point range.
        world: The shared emulated world (the process default if None).
    """

    def __init__(
        self, name: str, *, limits: HeaterLimits | None = None, world: World | None = None
    ) -> None:
        super().__init__(name, limits=limits)
        self._world_arg = world
        self.world = None
        self.model: HeaterModel | None = None

    def _on_configure(self) -> None:
        world = self._attach()
        with world.lock:
            self.model = world.heaters.get(self.name) or world.add_heater(self.name)

    def _on_shutdown(self) -> None:
        if self.model is not None and self.world is not None:
            with self.world.lock:
                self.model.enable(self.world.time_s, False)

    def _set_setpoint(self, temperature_c: float) -> None:
        world = self._answer()
        with world.lock:
            self.model.set_setpoint(world.time_s, temperature_c)

    def _enable(self, on: bool) -> None:
        world = self._answer()
        with world.lock:
            self.model.enable(world.time_s, on)

    def _temperature_c(self) -> float:
        world = self._answer()
        with world.lock:
            return self.model.temperature_c(world.time_s)

    def _setpoint_c(self) -> float:
        self._answer()
        return self.model.setpoint_c

    def _is_enabled(self) -> bool:
        self._answer()
        return self.model.enabled
