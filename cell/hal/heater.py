"""The ``Heater`` interface: a hot-air heater with a set-point, an enable and a thermometer.

Public methods check lifecycle and the configured set-point range, then call the driver's hook.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from typing import ClassVar

from cell.hal.device import Device
from cell.hal.errors import DeviceFault, LimitViolation
from cell.hal.limits import HeaterLimits


class Heater(Device):
    """An air heater; temperatures in degrees Celsius.

    Deactivating or closing an active heater switches its output off.

    Args:
        name: Device name from the cell configuration.
        limits: Accepted set-point range.
    """

    kind: ClassVar[str] = "heater"

    def __init__(self, name: str, *, limits: HeaterLimits | None = None) -> None:
        super().__init__(name)
        self.limits = limits or HeaterLimits()

    def set_setpoint(self, temperature_c: float) -> None:
        """Set the air temperature to regulate to, deg C.

        Raises:
            LimitViolation: Outside the configured set-point range; the set-point is unchanged.
        """
        self._require_active("change its set-point")
        t = float(temperature_c)
        lim = self.limits
        if not (math.isfinite(t) and lim.min_setpoint_c <= t <= lim.max_setpoint_c):
            raise LimitViolation(
                f"heater {self.name!r}: set-point {t:g} C is outside "
                f"[{lim.min_setpoint_c:g}, {lim.max_setpoint_c:g}] C; refused"
            )
        self._log.info("%s: set-point %.2f C", self.name, t)
        self._set_setpoint(t)

    def enable(self, on: bool = True) -> None:
        """Switch the heating output on (or off with ``on=False``)."""
        if on:
            self._require_active("switch its output on")
        else:
            # Switching off makes things safer, so it is allowed whenever connected.
            self._require_connected("switch its output off")
        self._log.info("%s: output %s", self.name, "on" if on else "off")
        self._enable(bool(on))

    def temperature_c(self) -> float:
        """Measured air temperature, deg C."""
        self._require_connected("report its temperature")
        return float(self._temperature_c())

    def setpoint_c(self) -> float:
        """The set-point the device is regulating to, deg C."""
        self._require_connected("report its set-point")
        return float(self._setpoint_c())

    def is_enabled(self) -> bool:
        """Whether the heating output is on, as the device reports it."""
        self._require_connected("report its output state")
        return bool(self._is_enabled())

    def _on_deactivate(self) -> None:
        self._enable(False)

    def _self_test(self) -> str:
        measured = float(self._temperature_c())
        if not -20.0 <= measured <= 150.0:
            raise DeviceFault(
                f"heater {self.name!r}: implausible air temperature {measured:.1f} C; "
                "check the sensor"
            )
        on = "on" if self._is_enabled() else "off"
        return f"air {measured:.1f} C, set-point {self._setpoint_c():.1f} C, output {on}"

    @abstractmethod
    def _set_setpoint(self, temperature_c: float) -> None:
        """Send a checked set-point, deg C."""

    @abstractmethod
    def _enable(self, on: bool) -> None:
        """Switch the output."""

    @abstractmethod
    def _temperature_c(self) -> float:
        """Read the measured temperature, deg C."""

    @abstractmethod
    def _setpoint_c(self) -> float:
        """Read the set-point, deg C."""

    @abstractmethod
    def _is_enabled(self) -> bool:
        """Read the output state."""
