"""The heater nozzle's air temperature: a first-order lag towards the set-point (or ambient).

Evaluated in closed form on the emulator's clock, so it costs nothing per physics step; it has
no notion of the HAL or of wall time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class HeaterModel:
    """Air temperature at the nozzle, deg C.

    Attributes:
        time_constant_s: First-order time constant of the air temperature, s.
        ambient_c: Temperature with the output off, deg C.
        setpoint_c: The regulated set-point, deg C.
        enabled: Whether the heating output is on.
    """

    time_constant_s: float = 1.5
    ambient_c: float = 21.0
    setpoint_c: float = 21.0
    enabled: bool = False

    def __post_init__(self) -> None:
        if not self.time_constant_s > 0:
            raise ValueError(f"time_constant_s must be positive, got {self.time_constant_s}")
        self._t0 = 0.0
        self._T0 = self.ambient_c

    def _goal(self) -> float:
        return self.setpoint_c if self.enabled else self.ambient_c

    def temperature_c(self, t_s: float) -> float:
        """Air temperature at emulator time ``t_s``, deg C."""
        dt = max(0.0, t_s - self._t0)
        goal = self._goal()
        return goal + (self._T0 - goal) * math.exp(-dt / self.time_constant_s)

    def _rebase(self, t_s: float) -> None:
        self._T0 = self.temperature_c(t_s)
        self._t0 = t_s

    def set_setpoint(self, t_s: float, setpoint_c: float) -> None:
        """Change the set-point at emulator time ``t_s``."""
        self._rebase(t_s)
        self.setpoint_c = float(setpoint_c)

    def enable(self, t_s: float, on: bool) -> None:
        """Switch the output at emulator time ``t_s``."""
        self._rebase(t_s)
        self.enabled = bool(on)
