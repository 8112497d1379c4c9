"""``canopen.gripper``: a pneumatic parallel gripper and its air-jet valve on one CiA 401 node.

Implements only the Gripper hooks; lifecycle, limits and logging stay in ``cell.hal.Gripper``.
The object-dictionary entries it uses are listed in ``docs/canopen.md``.
"""

from __future__ import annotations

import threading
from typing import Any

from cell.hal.errors import CommandRejected, DeviceTimeout
from cell.hal.gripper import Gripper, GripState
from cell.hal.limits import GripperLimits
from drivers.canopen.node import COMMON_ENTRIES, open_node
from drivers.canopen.options import Entry, NodeOptions

PROFILE = 401
INPUTS = Entry(0x6000, 1, "read input 8-bit: finger and valve sensors")
OUTPUTS = Entry(0x6200, 1, "write output 8-bit: bit 0 closes the fingers")
ERROR_MODE_FINGERS = Entry(0x6206, 1, "error mode output 1h-8h (finger valve)")
ERROR_MODE_AIR = Entry(0x6206, 2, "error mode output 9h-10h (air-jet valve)")
ERROR_VALUE_AIR = Entry(0x6207, 2, "error value output 9h-10h (air-jet valve)")
PULSE_MS = Entry(0x2100, 1, "air-jet pulse time, ms")
PULSE_REQUEST = Entry(0x2100, 2, "air-jet pulse request counter")
PULSE_ACK = Entry(0x2100, 3, "air-jet pulse acknowledge counter")
NEEDED = (
    *COMMON_ENTRIES, INPUTS, OUTPUTS, ERROR_MODE_FINGERS, ERROR_MODE_AIR, ERROR_VALUE_AIR,
    PULSE_MS, PULSE_REQUEST, PULSE_ACK,
)  # fmt: skip
RPDO = (OUTPUTS, PULSE_MS, PULSE_REQUEST)
TPDO = (INPUTS, PULSE_ACK)
DEFAULT_EDS = "layup-gripper-cia401.eds"

#: Input bits of 0x6000:01.
DI_OPEN, DI_CLOSED_EMPTY, DI_GRIPPED, DI_AIR_VALVE = 0x01, 0x02, 0x04, 0x08


def grip_state(inputs: int) -> GripState:
    """The grip state the finger sensors of ``inputs`` (0x6000:01) describe."""
    fingers = inputs & (DI_OPEN | DI_CLOSED_EMPTY | DI_GRIPPED)
    return {
        0: GripState.MOVING,
        DI_OPEN: GripState.OPEN,
        DI_CLOSED_EMPTY: GripState.CLOSED_EMPTY,
        DI_GRIPPED: GripState.HOLDING,
    }.get(fingers, GripState.UNKNOWN)  # two sensors at once: a wiring or sensor fault


class CanOpenGripper(Gripper):
    """A pneumatic two-finger gripper with an air-jet channel on a CiA 401 I/O node.

    The finger valve is digital output 1 (RPDO1); three position sensors and the air valve's
    feedback are digital inputs 1-4 (TPDO1). The air jet is a timed pulse the device runs
    itself (0x2100), so a lost host can never leave it blowing.

    Args:
        name: Device name.
        limits: Air-pulse and finger-motion bounds.
        interface: python-can interface (``socketcan``, ``virtual``, ...).
        channel: Bus channel (``can0``, ...).
        node_id: CANopen node id, 1..127.
        eds: The device's EDS file (path, or a name shipped in ``drivers/canopen/eds``).
        heartbeat_consumer_s: Consumer time, s: a device silent this long is reported lost.
        response_timeout_s: SDO and command-confirmation timeout, s.
        connect_timeout_s: Time allowed for boot-up and for reaching OPERATIONAL, s.
        bitrate: Bit rate for interfaces that set it, bit/s.
        simulate: Run the device simulator in-process (virtual interface only).
        simulator: Options of the simulated gripper (``finger_travel_s``, ...).
    """

    def __init__(
        self,
        name: str,
        *,
        limits: GripperLimits | None = None,
        interface: str = "socketcan",
        channel: str = "can0",
        node_id: int = 0x11,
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
            name, opts, NEEDED, "canopen.gripper", PROFILE, _simulator, self._enter_error
        )
        self._outputs = 0
        self._pulse_request = 0
        # One command at a time: the RPDO image (fingers, pulse) is shared by all of them.
        self._command_lock = threading.Lock()

    def _on_configure(self) -> None:
        self.node.open()
        self._start()

    def _on_recover(self) -> None:
        self.node.reopen()  # a fresh bus connection: the fault may have been the bus's
        self._start()

    def _start(self) -> None:
        def configure() -> None:
            # On a communication error or NMT stop the finger valve keeps its state (a held
            # ply is not dropped) and the air-jet valve closes.
            self.node.write(ERROR_MODE_FINGERS, 0x00)
            self.node.write(ERROR_MODE_AIR, 0x01)
            self.node.write(ERROR_VALUE_AIR, 0x00)
            self.node.map_pdos(RPDO, TPDO, event_timer_ms=self.node.options.producer_time_ms)

        self.node.start_up(configure)
        # Take over whatever the fingers do now; a reconnect must not move them.
        self._outputs = self.node.read(OUTPUTS)
        self._pulse_request = self.node.read(PULSE_REQUEST)

    def _on_shutdown(self) -> None:
        self.node.release()
        self.node.close()

    def _inputs(self) -> int:
        return int(self.node.state()[0])

    def _move(self, close: bool, what: str) -> GripState:
        want = {GripState.CLOSED_EMPTY, GripState.HOLDING} if close else {GripState.OPEN}
        if grip_state(self._inputs()) in want and bool(self._outputs & 1) == close:
            return grip_state(self._inputs())
        self._outputs = (self._outputs | 1) if close else (self._outputs & ~1)
        seq = self.node.send_rpdo((self._outputs, 0, self._pulse_request))
        timeout = self.limits.motion_timeout_s
        done = self.node.wait_state(
            lambda v: grip_state(v[0]) in want or grip_state(v[0]) is GripState.UNKNOWN,
            after=seq,
            timeout_s=timeout,
        )
        if done is None:
            err = DeviceTimeout(
                f"gripper {self.name!r}: fingers not {'closed' if close else 'open'} "
                f"{timeout:g} s after {what} (sensors 0x{self._inputs():02X}); check for a jam"
            )
            self._enter_error(err)
            raise err
        return grip_state(done[0])

    def _open_fingers(self) -> GripState:
        with self._command_lock:
            return self._move(False, "open")

    def _close_fingers(self) -> GripState:
        with self._command_lock:
            return self._move(True, "close")

    def _grip_state(self) -> GripState:
        return grip_state(self._inputs())

    def _air_pulse(self, duration_s: float) -> None:
        with self._command_lock:
            self._pulse(duration_s)

    def _pulse(self, duration_s: float) -> None:
        if self._inputs() & DI_AIR_VALVE:
            raise CommandRejected(f"gripper {self.name!r}: air valve still open; pulse refused")
        ms = max(1, round(duration_s * 1000))
        request = (self._pulse_request + 1) & 0xFF
        seq = self.node.send_rpdo((self._outputs, ms, request))
        self._pulse_request = request
        t = self.node.options.response_timeout_s
        if self.node.wait_state(lambda v: v[1] == request, after=seq, timeout_s=t) is None:
            raise CommandRejected(
                f"gripper {self.name!r}: node {self.node.node_id:#04x} did not acknowledge an "
                f"air pulse of {ms} ms within {t:g} s"
            )

    def _self_test(self) -> str:
        valve = "open" if self._inputs() & DI_AIR_VALVE else "closed"
        return (
            f"{self.node.describe()}; {super()._self_test()}, air valve {valve}; "
            f"heartbeat consumer {self.node.options.heartbeat_consumer_s:g} s"
        )


def _simulator() -> type:
    from drivers.canopen.simulator import GripperSimulator

    return GripperSimulator
