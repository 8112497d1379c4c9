"""``can.heater``: the hot-air heater over CAN, speaking the layup frame protocol.

Implements only the Heater hooks; lifecycle, limits and logging stay in ``cell.hal.Heater``.
"""

from __future__ import annotations

from typing import Any

from cell.hal.heater import Heater
from cell.hal.limits import HeaterLimits
from drivers.can import protocol as p
from drivers.can.node import CanNode, NodeOptions


class CanHeater(Heater):
    """A heater node on a CAN bus.

    Args:
        name: Device name.
        limits: Set-point range (checked before anything is sent).
        interface: python-can interface (``socketcan``, ``virtual``, ...).
        channel: Bus channel (``can0``, ...).
        node_id: Node id, 1..63.
        heartbeat_period_s: Supervision period, s; loss is reported within it.
        response_timeout_s: Acknowledgement timeout, s.
        connect_timeout_s: Time to wait for the first heartbeat, s.
        bitrate: Bit rate for interfaces that set it, bit/s.
        simulate: Run the device simulator in-process (virtual interface only).
        simulator: Options of the simulated heater (``time_constant_s``, ``ambient_c``, ...).
    """

    def __init__(
        self,
        name: str,
        *,
        limits: HeaterLimits | None = None,
        interface: str = "socketcan",
        channel: str = "can0",
        node_id: int = 0x10,
        heartbeat_period_s: float = 0.5,
        response_timeout_s: float = 0.1,
        connect_timeout_s: float = 1.0,
        bitrate: int | None = None,
        simulate: bool = False,
        simulator: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(name, limits=limits)
        opts = NodeOptions(
            interface=interface,
            channel=channel,
            node_id=node_id,
            heartbeat_period_s=heartbeat_period_s,
            response_timeout_s=response_timeout_s,
            connect_timeout_s=connect_timeout_s,
            bitrate=bitrate,
            simulate=simulate,
            simulator=simulator or {},
        )
        self.node = CanNode(name, opts, self._enter_error)

    # Inactive means the output is off, whatever the device was left doing by an earlier host
    # or before a fault: both connecting and recovering switch it off explicitly.
    def _on_configure(self) -> None:
        self.node.open(p.DeviceType.HEATER)
        self._enable(False)

    def _on_recover(self) -> None:
        self.node.reconnect(p.DeviceType.HEATER)
        self._enable(False)

    def _on_shutdown(self) -> None:
        self.node.close()

    def _read(self) -> tuple[float, float, bool]:
        r = self.node.link.request(p.Op.HEATER_READ)
        return (
            p.decode_celsius(r.payload[0:2]),
            p.decode_celsius(r.payload[2:4]),
            bool(r.payload[4]),
        )

    def _set_setpoint(self, temperature_c: float) -> None:
        self.node.link.request(p.Op.HEATER_SETPOINT, p.encode_celsius(temperature_c))

    def _enable(self, on: bool) -> None:
        self.node.link.request(p.Op.HEATER_ENABLE, bytes((int(on),)))

    def _temperature_c(self) -> float:
        return self._read()[0]

    def _setpoint_c(self) -> float:
        return self._read()[1]

    def _is_enabled(self) -> bool:
        return self._read()[2]

    def _self_test(self) -> str:
        return (
            f"{self.node.describe()}; {super()._self_test()}; "
            f"heartbeat {self.node.options.heartbeat_period_s:g} s"
        )
