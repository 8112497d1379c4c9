"""What every PyBullet fake shares: finding its world and answering (or not, under a fault).

No HAL checks here (the HAL base classes do them); only the emulator-facing plumbing.
"""

from __future__ import annotations

from cell.hal.errors import DeviceTimeout
from sim.world import World


class SimDevice:
    """Mixin for the fakes: ``self.world`` after configure, and the device-timeout fault."""

    _world_arg: World | None
    world: World | None

    def _attach(self) -> World:
        from drivers.pybullet.worlds import default_world

        self.world = self._world_arg if self._world_arg is not None else default_world()
        return self.world

    def _answer(self) -> World:
        """Return the world, or raise :class:`DeviceTimeout` while the device is silenced."""
        world = self.world
        if world is None:
            world = self._attach()
        if world.timed_out(self.name):  # type: ignore[attr-defined]
            err = DeviceTimeout(
                f"{self.kind} {self.name!r} did not answer (emulated device timeout)"  # type: ignore[attr-defined]
            )
            self._enter_error(err)  # type: ignore[attr-defined]
            raise err
        return world
