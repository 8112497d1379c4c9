"""``canopen.heater``: a hot-air heater controller on CANopen (CiA 404 measuring/controller).

Implements only the Heater hooks; lifecycle, limits and logging stay in ``cell.hal.Heater``.
The object-dictionary entries it uses are listed in ``docs/canopen.md``.
"""

from __future__ import annotations

import threading
from typing import Any

from cell.hal.errors import CommandRejected, DeviceTimeout
from cell.hal.heater import Heater
from cell.hal.limits import HeaterLimits
from drivers.canopen.node import COMMON_ENTRIES, open_node
from drivers.canopen.options import Entry, NodeOptions

PROFILE = 404
PV = Entry(0x7130, 1, "AI input PV (air temperature)")
DECIMALS = Entry(0x6132, 1, "AI decimal digits PV")
SETPOINT = Entry(0x2000, 1, "controller set-point")
CONTROL = Entry(0x2000, 2, "controller control (bit 0: output on)")
STATUS = Entry(0x2000, 3, "controller status (bit 0 output on, bit 1 over-temperature)")
NEEDED = (*COMMON_ENTRIES, PV, DECIMALS, SETPOINT, CONTROL, STATUS)
#: RPDO1 and TPDO1 contents, in mapping order.
RPDO = (SETPOINT, CONTROL)
TPDO = (PV, SETPOINT, STATUS)
DEFAULT_EDS = "layup-heater-cia404.eds"


class CanOpenHeater(Heater):
    """A CiA 404 temperature controller driving the hot-air heater.

    Set-point and output enable go out in RPDO1; air temperature, the set-point the device
    took and its status come back in TPDO1, which confirms every command.

    Args:
        name: Device name.
        limits: Set-point range (checked before anything is sent).
        interface: python-can interface (``socketcan``, ``virtual``, ...).
        channel: Bus channel (``can0``, ...).
        node_id: CANopen node id, 1..127.
        eds: The device's EDS file (path, or a name shipped in ``drivers/canopen/eds``).
        heartbeat_consumer_s: Consumer time, s: a device silent this long is reported lost.
        response_timeout_s: SDO and command-confirmation timeout, s.
        connect_timeout_s: Time allowed for boot-up and for reaching OPERATIONAL, s.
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
        eds: str = DEFAULT_EDS,
        heartbeat_consumer_s: float = 0.5,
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
            eds=eds,
            heartbeat_consumer_s=heartbeat_consumer_s,
            response_timeout_s=response_timeout_s,
            connect_timeout_s=connect_timeout_s,
            bitrate=bitrate,
            simulate=simulate,
            simulator=simulator or {},
        )
        self.node = open_node(
            name, opts, NEEDED, "canopen.heater", PROFILE, _simulator, self._enter_error
        )
        self._scale = 0.1
        self._command = (0, 0)  # set-point (device units), control byte
        # One command at a time: each is sent and confirmed before the next is built.
        self._command_lock = threading.Lock()

    # Inactive means the output is off, whatever the device was left doing before: connecting
    # and recovering both switch it off explicitly.
    def _on_configure(self) -> None:
        self.node.open()
        self._start()

    def _on_recover(self) -> None:
        self.node.reopen()  # a fresh bus connection: the fault may have been the bus's
        self._start()

    def _start(self) -> None:
        def configure() -> None:
            self._scale = 10.0 ** -self.node.read(DECIMALS)
            self.node.map_pdos(RPDO, TPDO, event_timer_ms=self.node.options.producer_time_ms)

        self.node.start_up(configure)
        self._command = (self.node.read(SETPOINT), 0)
        self._enable(False)

    def _on_shutdown(self) -> None:
        self.node.release()
        self.node.close()

    def _send_locked(self, setpoint: int, control: int, what: str) -> None:
        def taken(v: tuple[Any, ...]) -> bool:
            return v[1] == setpoint and (v[2] & 1) == (control & 1)

        already = taken(self.node.state())
        self._command = (setpoint, control)
        seq = self.node.send_rpdo((setpoint, control))
        if already:  # nothing changes, so the device sends no new TPDO to wait for
            return
        t = self.node.options.response_timeout_s
        if self.node.wait_state(taken, after=seq, timeout_s=t) is not None:
            return
        if self.node.wait_state(lambda v: True, after=seq, timeout_s=0) is None:
            err = DeviceTimeout(
                f"heater {self.name!r}: no TPDO from node {self.node.node_id:#04x} within "
                f"{t:g} s of {what}"
            )
            self.node.declare(err)
            raise err
        v = self.node.state()
        raise CommandRejected(
            f"heater {self.name!r}: device did not take {what} (it reports set-point "
            f"{v[1] * self._scale:g} C, output {'on' if v[2] & 1 else 'off'}); outside its range?"
        )

    def _set_setpoint(self, temperature_c: float) -> None:
        raw = round(temperature_c / self._scale)
        with self._command_lock:
            self._send_locked(raw, self._command[1], f"set-point {temperature_c:g} C")

    def _enable(self, on: bool) -> None:
        with self._command_lock:
            self._send_locked(self._command[0], int(on), f"output {'on' if on else 'off'}")

    def _temperature_c(self) -> float:
        return self.node.state()[0] * self._scale

    def _setpoint_c(self) -> float:
        return self.node.state()[1] * self._scale

    def _is_enabled(self) -> bool:
        return bool(self.node.state()[2] & 1)

    def _self_test(self) -> str:
        register = self.node.read(Entry(0x1001, 0, "error register"))
        return (
            f"{self.node.describe()}; {super()._self_test()}; error register 0x{register:02X}; "
            f"heartbeat consumer {self.node.options.heartbeat_consumer_s:g} s"
        )


def _simulator() -> type:
    from drivers.canopen.simulator import HeaterSimulator

    return HeaterSimulator
