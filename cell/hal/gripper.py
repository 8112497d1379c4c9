"""The ``Gripper`` interface: two fingers and an air-jet channel that releases a tacky ply.

Public methods check lifecycle and limits, then call the driver's hook; no device I/O here.
"""

from __future__ import annotations

import enum
import math
from abc import abstractmethod
from typing import ClassVar

from cell.hal.device import Device
from cell.hal.errors import DeviceFault, LimitViolation
from cell.hal.limits import GripperLimits


class GripState(enum.Enum):
    """What the fingers are doing."""

    OPEN = "open"
    CLOSED_EMPTY = "closed-empty"  # closed fully: nothing between the fingers
    HOLDING = "holding"  # stopped on something: the ply is held
    MOVING = "moving"
    UNKNOWN = "unknown"


class Gripper(Device):
    """A two-finger gripper with an air-jet valve.

    Args:
        name: Device name from the cell configuration.
        limits: Air-pulse and motion-time bounds.
    """

    kind: ClassVar[str] = "gripper"

    def __init__(self, name: str, *, limits: GripperLimits | None = None) -> None:
        super().__init__(name)
        self.limits = limits or GripperLimits()

    # The finger commands are not called open()/close(): close() is the lifecycle release
    # every device has, and a gripper that dropped its ply on close() would be a trap.

    def open_fingers(self) -> GripState:
        """Open the fingers and wait until they are open; returns the final state."""
        self._require_active("open its fingers")
        self._log.info("%s: open fingers", self.name)
        return self._open_fingers()

    def close_fingers(self) -> GripState:
        """Close the fingers and wait until they stop; HOLDING means something is held."""
        self._require_active("close its fingers")
        self._log.info("%s: close fingers", self.name)
        return self._close_fingers()

    def grip_state(self) -> GripState:
        """The fingers' current state."""
        self._require_connected("report its grip state")
        return self._grip_state()

    def air_pulse(self, duration_s: float) -> None:
        """Open the air-jet valve for ``duration_s`` seconds (it closes by itself).

        Raises:
            LimitViolation: The duration is not in (0, ``limits.max_air_pulse_s``].
        """
        self._require_active("pulse its air jet")
        d = float(duration_s)
        if not (math.isfinite(d) and 0 < d <= self.limits.max_air_pulse_s):
            raise LimitViolation(
                f"gripper {self.name!r}: air pulse of {d:g} s is outside "
                f"(0, {self.limits.max_air_pulse_s:g}] s; refused"
            )
        self._log.info("%s: air pulse %.3f s", self.name, d)
        self._air_pulse(d)

    def _self_test(self) -> str:
        state = self._grip_state()
        if state is GripState.UNKNOWN:
            raise DeviceFault(f"gripper {self.name!r}: finger state unknown; check the sensor")
        return f"fingers {state.value}"

    @abstractmethod
    def _open_fingers(self) -> GripState:
        """Open the fingers, waiting at most ``limits.motion_timeout_s``."""

    @abstractmethod
    def _close_fingers(self) -> GripState:
        """Close the fingers, waiting at most ``limits.motion_timeout_s``."""

    @abstractmethod
    def _grip_state(self) -> GripState:
        """Read the finger state."""

    @abstractmethod
    def _air_pulse(self, duration_s: float) -> None:
        """Start an air pulse of a checked duration."""
