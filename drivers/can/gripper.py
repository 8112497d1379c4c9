"""``can.gripper``: the two-finger gripper and its air-jet valve over CAN (layup frame protocol).

Implements only the Gripper hooks; lifecycle, limits and logging stay in ``cell.hal.Gripper``.
"""

from __future__ import annotations

import time
from typing import Any

from cell.hal.errors import DeviceTimeout
from cell.hal.gripper import Gripper, GripState
from cell.hal.limits import GripperLimits
from drivers.can import protocol as p
from drivers.can.node import CanNode, NodeOptions

_STATES = {
    p.FingerState.OPEN: GripState.OPEN,
    p.FingerState.CLOSED_EMPTY: GripState.CLOSED_EMPTY,
    p.FingerState.HOLDING: GripState.HOLDING,
    p.FingerState.MOVING: GripState.MOVING,
}

#: Interval between state reads while the fingers move, s: a fraction of a finger stroke
#: (~0.15 s) so the caller learns of the end quickly, without flooding the bus.
POLL_S = 0.01


class CanGripper(Gripper):
    """A gripper node on a CAN bus.

    Args:
        name: Device name.
        limits: Air-pulse and finger-motion bounds.
        interface: python-can interface (``socketcan``, ``virtual``, ...).
        channel: Bus channel (``can0``, ...).
        node_id: Node id, 1..63.
        heartbeat_period_s: Supervision period, s; loss is reported within it.
        response_timeout_s: Acknowledgement timeout, s.
        connect_timeout_s: Time to wait for the first heartbeat, s.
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

    def _on_configure(self) -> None:
        self.node.open(p.DeviceType.GRIPPER)

    def _on_recover(self) -> None:
        self.node.reconnect(p.DeviceType.GRIPPER)

    def _on_shutdown(self) -> None:
        self.node.close()

    def _read(self) -> tuple[GripState, bool]:
        r = self.node.link.request(p.Op.GRIPPER_READ)
        try:
            state = _STATES[p.FingerState(r.payload[0])]
        except ValueError:
            state = GripState.UNKNOWN
        return state, bool(r.payload[1])

    def _move(self, op: p.Op, what: str) -> GripState:
        self.node.link.request(op)
        deadline = time.monotonic() + self.limits.motion_timeout_s
        while True:
            state, _ = self._read()
            if state is not GripState.MOVING:
                return state
            if time.monotonic() > deadline:
                err = DeviceTimeout(
                    f"gripper {self.name!r}: fingers still moving "
                    f"{self.limits.motion_timeout_s:g} s after {what}; check for a jam"
                )
                self._enter_error(err)
                raise err
            time.sleep(POLL_S)

    def _open_fingers(self) -> GripState:
        return self._move(p.Op.GRIPPER_OPEN, "open")

    def _close_fingers(self) -> GripState:
        return self._move(p.Op.GRIPPER_CLOSE, "close")

    def _grip_state(self) -> GripState:
        return self._read()[0]

    def _air_pulse(self, duration_s: float) -> None:
        self.node.link.request(p.Op.GRIPPER_AIR_PULSE, p.encode_ms(duration_s))

    def _self_test(self) -> str:
        _, valve = self._read()
        return (
            f"{self.node.describe()}; {super()._self_test()}, air valve "
            f"{'open' if valve else 'closed'}; heartbeat {self.node.options.heartbeat_period_s:g} s"
        )
