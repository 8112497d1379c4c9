"""Driver options of a CAN device node and the optional in-process simulator behind them.

Shared by the heater and gripper drivers; knows the bus options, not device semantics.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from cell.hal.errors import DriverOptionError, HalError
from drivers.can import protocol as p
from drivers.can.link import CanLink, Identity, check_bus_options
from drivers.can.simulator import SIMULATORS, DeviceSimulator


@dataclass(frozen=True)
class NodeOptions:
    """Validated options of one CAN device (the ``options:`` of a cell-config device).

    Attributes:
        interface: python-can interface name.
        channel: Channel on the interface.
        node_id: Device node id, 1..63.
        heartbeat_period_s: Supervision period, s; loss is reported within it.
        response_timeout_s: Acknowledgement timeout of a request, s.
        connect_timeout_s: Time to wait for the device's first heartbeat, s.
        bitrate: Bit rate, bit/s, for interfaces that set it; None leaves it alone.
        simulate: Start an in-process device simulator on the bus (virtual interface only).
        simulator: Keyword options of the simulator (e.g. ``time_constant_s``).
    """

    interface: str
    channel: str
    node_id: int
    heartbeat_period_s: float = 0.5
    response_timeout_s: float = 0.1
    connect_timeout_s: float = 1.0
    bitrate: int | None = None
    simulate: bool = False
    simulator: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_bus_options(self.interface, self.channel)
        try:
            p.check_node_id(self.node_id)
        except ValueError as exc:
            raise DriverOptionError("node_id", str(exc)) from None
        for key, lo, hi in (
            ("heartbeat_period_s", 0.02, 10.0),
            ("response_timeout_s", 0.005, 5.0),
            ("connect_timeout_s", 0.01, 60.0),
        ):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise DriverOptionError(key, f"{key} must be in [{lo:g}, {hi:g}] s, got {v!r}")
        if self.response_timeout_s >= self.heartbeat_period_s:
            raise DriverOptionError(
                "response_timeout_s",
                f"response_timeout_s ({self.response_timeout_s:g} s) must be shorter than "
                f"heartbeat_period_s ({self.heartbeat_period_s:g} s), or a silent device "
                "could block a request past its loss deadline",
            )
        if self.bitrate is not None and not (isinstance(self.bitrate, int) and self.bitrate > 0):
            raise DriverOptionError(
                "bitrate", f"bitrate must be a positive integer, got {self.bitrate!r}"
            )
        if not isinstance(self.simulate, bool):
            raise DriverOptionError(
                "simulate", f"simulate must be true or false, got {self.simulate!r}"
            )
        if self.simulate and self.interface != "virtual":
            raise DriverOptionError(
                "simulate",
                f"simulate: true runs a device simulator on the bus, which is only safe on "
                f"interface: virtual (got {self.interface!r}); remove simulate for real hardware",
            )
        if not isinstance(self.simulator, Mapping):
            raise DriverOptionError("simulator", "simulator must be a mapping of options")


class CanNode:
    """A device node: its link and, when simulated, the simulator answering on its behalf."""

    def __init__(
        self, label: str, options: NodeOptions, on_fault: Callable[[HalError], None]
    ) -> None:
        self.options = options
        self.link = CanLink(
            label,
            interface=options.interface,
            channel=options.channel,
            node_id=options.node_id,
            heartbeat_period_s=options.heartbeat_period_s,
            response_timeout_s=options.response_timeout_s,
            connect_timeout_s=options.connect_timeout_s,
            bitrate=options.bitrate,
            on_fault=on_fault,
        )
        self.simulator: DeviceSimulator | None = None
        self.identity: Identity | None = None

    def open(self, expected: p.DeviceType) -> Identity:
        """Start the simulator if asked, then open and identify the device."""
        o = self.options
        if o.simulate and self.simulator is None:
            try:
                self.simulator = SIMULATORS[expected](
                    o.node_id, channel=o.channel, interface=o.interface, **dict(o.simulator)
                ).start()
            except TypeError as exc:
                raise DriverOptionError("simulator", f"bad simulator option: {exc}") from exc
        self.identity = self.link.open(expected)
        return self.identity

    def reconnect(self, expected: p.DeviceType) -> Identity:
        """Run the handshake again after a fault."""
        self.identity = self.link.reconnect(expected)
        return self.identity

    def close(self) -> None:
        """Release the device, close the link, stop the simulator; harmless twice."""
        self.link.release()
        self.link.close()
        if self.simulator is not None:
            self.simulator.stop()
            self.simulator = None

    def describe(self) -> str:
        """Where the device is, for messages and self-tests."""
        o = self.options
        where = f"node {o.node_id:#04x} on {o.interface}:{o.channel}"
        if self.identity is not None:
            fw = self.identity.firmware
            where += f", firmware {fw >> 8}.{fw & 0xFF}"
        if self.simulator is not None:
            where += " (simulated)"
        return where
