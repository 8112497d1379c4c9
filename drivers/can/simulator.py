"""Simulated CAN devices (heater, gripper) that speak the layup frame protocol on any bus.

For tests and for running a cell without hardware on python-can's ``virtual`` interface. They
model only what the protocol exposes, with faults to inject; they share no code path with the
host drivers beyond the frame codecs, so a driver bug cannot hide behind them.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from types import TracebackType

import can

from drivers.can import protocol as p

log = logging.getLogger(__name__)


class DeviceSimulator:
    """A protocol node in a background thread: heartbeat, host guard, requests, faults.

    Args:
        node_id: Node id, 1..63.
        channel: Bus channel (a virtual channel name by default).
        interface: python-can interface.
        boot_heartbeat_period_s: Heartbeat period until the host configures another one.
    """

    device_type: p.DeviceType

    def __init__(
        self,
        node_id: int,
        *,
        channel: str = "layup-sim",
        interface: str = "virtual",
        boot_heartbeat_period_s: float = 0.1,
    ) -> None:
        self.node_id = p.check_node_id(node_id)
        self.channel = channel
        self.interface = interface
        self.heartbeat_period_s = boot_heartbeat_period_s
        self.guard_time_s = 0.0
        self.faults = p.FaultFlag.NONE
        self.requests_seen = 0
        #: Delay before each response is sent, s: a slow or congested device (fault injection).
        self.response_delay_s = 0.0
        self._delayed: list[tuple[float, can.Message]] = []
        self._silent = False
        self._heartbeat_stopped = False
        self._nack_next: list[int] = []
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._last_host_beat: float | None = None
        self._hb_counter = 0
        self._clock = time.monotonic()

    # -- running -------------------------------------------------------------------------

    def start(self) -> DeviceSimulator:
        """Open the bus and start answering in a daemon thread."""
        if self._thread is not None:
            return self
        self._bus = can.Bus(interface=self.interface, channel=self.channel)
        self._stop.clear()
        self._clock = time.monotonic()
        self._thread = threading.Thread(
            target=self._run, name=f"can-sim-{self.node_id:#04x}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and release the bus; harmless to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> DeviceSimulator:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- fault injection -----------------------------------------------------------------

    def silence(self) -> None:
        """Stop answering and stop the heartbeat, as a device that lost power does."""
        with self._lock:
            self._silent = True

    def stop_heartbeat(self) -> None:
        """Keep answering requests but send no more heartbeats."""
        with self._lock:
            self._heartbeat_stopped = True

    def resume(self) -> None:
        """Undo ``silence()`` and ``stop_heartbeat()``."""
        with self._lock:
            self._silent = False
            self._heartbeat_stopped = False

    def nack_next(self, count: int = 1, status: p.Status = p.Status.BUSY) -> None:
        """Refuse the next ``count`` requests with ``status``."""
        with self._lock:
            self._nack_next.extend([int(status)] * count)

    def raise_fault(self, flags: p.FaultFlag) -> None:
        """Report a device fault in the heartbeat and go to the safe state."""
        with self._lock:
            self.faults |= flags
            self._safe()

    def send_error_frame(self, *, bus_off: bool = False) -> None:
        """Put a CAN error frame on the bus (bus-off if asked), as a controller reports one."""
        bus = self._bus
        if bus is None:
            raise RuntimeError("simulator is not running")
        aid = p.CAN_ERR_BUSOFF if bus_off else 0x004  # 0x004: controller problem
        bus.send(can.Message(arbitration_id=aid, is_error_frame=True, dlc=8, data=bytes(8)))

    # -- the thread ----------------------------------------------------------------------

    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        next_beat = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                msg = bus.recv(timeout=max(0.0, min(next_beat - now, 0.005)))
            except can.CanError:
                return
            now = time.monotonic()
            with self._lock:
                self._advance(now)
                if msg is not None and not msg.is_error_frame:
                    self._on_frame(bus, msg, now)
                while self._delayed and self._delayed[0][0] <= now:
                    bus.send(self._delayed.pop(0)[1])
                if now >= next_beat:
                    next_beat = now + self.heartbeat_period_s
                    if not (self._silent or self._heartbeat_stopped):
                        self._hb_counter += 1
                        bus.send(
                            p.Heartbeat(
                                self.node_id, self._node_state(), int(self.faults), self._hb_counter
                            ).to_message()
                        )

    def _advance(self, now: float) -> None:
        dt = now - self._clock
        self._clock = now
        if dt > 0:
            self.step(dt)
        if (
            self.guard_time_s > 0
            and self._last_host_beat is not None
            and now - self._last_host_beat > self.guard_time_s
            and not self.faults & p.FaultFlag.HOST_LOST
        ):
            log.warning("sim node %#04x: host lost; going safe", self.node_id)
            self.faults |= p.FaultFlag.HOST_LOST
            self._safe()

    def _on_frame(self, bus: can.BusABC, msg: can.Message, now: float) -> None:
        aid = msg.arbitration_id
        if aid == p.HOST_HEARTBEAT_BASE + self.node_id:
            self._last_host_beat = now
            return
        if aid != p.REQUEST_BASE + self.node_id or self._silent:
            return
        req = p.Request.from_message(msg)
        self.requests_seen += 1
        if self._nack_next:
            status, payload = self._nack_next.pop(0), b""
        else:
            status, payload = self._dispatch(req, now)
        resp = p.Response(self.node_id, req.op, req.seq, status, payload).to_message()
        if self.response_delay_s > 0:
            self._delayed.append((now + self.response_delay_s, resp))
        else:
            bus.send(resp)

    def _dispatch(self, req: p.Request, now: float) -> tuple[int, bytes]:
        if req.op == p.Op.IDENTIFY:
            return p.Status.ACK, bytes((self.device_type, p.PROTOCOL_VERSION, 0x00, 0x01))
        if req.op == p.Op.CONFIGURE_HEARTBEAT:
            period, guard = p.decode_ms(req.payload[0:2]), p.decode_ms(req.payload[2:4])
            if period <= 0:
                return p.Status.BAD_VALUE, b""
            self.heartbeat_period_s, self.guard_time_s = period, guard
            self._last_host_beat = now
            return p.Status.ACK, b""
        if req.op == p.Op.CLEAR_FAULT:
            self.faults = p.FaultFlag.NONE
            return p.Status.ACK, b""
        if self.faults and req.op in self.actuating_ops:
            return p.Status.FAULT, b""
        return self.handle(req)

    def _node_state(self) -> int:
        if self.faults:
            return p.NodeState.FAULT
        return p.NodeState.ENABLED if self.is_enabled() else p.NodeState.READY

    # -- device model (subclasses) -------------------------------------------------------

    actuating_ops: frozenset[int] = frozenset()

    def step(self, dt: float) -> None:
        """Advance the device model by ``dt`` seconds."""

    def handle(self, req: p.Request) -> tuple[int, bytes]:
        """Answer a device-specific request: ``(status, payload)``."""
        return p.Status.UNKNOWN_OP, b""

    def is_enabled(self) -> bool:
        """Whether the device's output is on (reported as ENABLED in the heartbeat)."""
        return False

    def _safe(self) -> None:
        """Switch outputs off (called with the lock held)."""


class HeaterSimulator(DeviceSimulator):
    """A hot-air heater: first-order thermal response with time constant ``time_constant_s``.

    With the output on, the air temperature relaxes exponentially to the set-point; with it off,
    to ambient. Above ``over_temperature_c`` it trips and reports OVER_TEMPERATURE.

    Args:
        node_id: Node id.
        time_constant_s: Thermal time constant, s.
        ambient_c: Ambient temperature, deg C.
        max_setpoint_c: Highest set-point the device accepts, deg C.
        over_temperature_c: Trip temperature, deg C.
        **kwargs: Passed to :class:`DeviceSimulator`.
    """

    device_type = p.DeviceType.HEATER
    actuating_ops = frozenset({p.Op.HEATER_ENABLE, p.Op.HEATER_SETPOINT})

    def __init__(
        self,
        node_id: int,
        *,
        time_constant_s: float = 8.0,
        ambient_c: float = 21.0,
        max_setpoint_c: float = 120.0,
        over_temperature_c: float = 130.0,
        **kwargs: object,
    ) -> None:
        super().__init__(node_id, **kwargs)  # type: ignore[arg-type]
        if time_constant_s <= 0:
            raise ValueError(f"time_constant_s must be positive, got {time_constant_s}")
        self.time_constant_s = float(time_constant_s)
        self.ambient_c = float(ambient_c)
        self.max_setpoint_c = float(max_setpoint_c)
        self.over_temperature_c = float(over_temperature_c)
        self.temperature_c = self.ambient_c
        self.setpoint_c = self.ambient_c
        self.enabled = False

    def step(self, dt: float) -> None:  # noqa: D102
        target = self.setpoint_c if self.enabled else self.ambient_c
        self.temperature_c += (target - self.temperature_c) * (
            1.0 - math.exp(-dt / self.time_constant_s)
        )
        if self.temperature_c > self.over_temperature_c:
            self.faults |= p.FaultFlag.OVER_TEMPERATURE
            self._safe()

    def handle(self, req: p.Request) -> tuple[int, bytes]:  # noqa: D102
        if req.op == p.Op.HEATER_ENABLE:
            if req.payload[0] not in (0, 1):
                return p.Status.BAD_VALUE, b""
            self.enabled = bool(req.payload[0])
            return p.Status.ACK, b""
        if req.op == p.Op.HEATER_SETPOINT:
            t = p.decode_celsius(req.payload)
            if not 0.0 <= t <= self.max_setpoint_c:
                return p.Status.BAD_VALUE, b""
            self.setpoint_c = t
            return p.Status.ACK, b""
        if req.op == p.Op.HEATER_READ:
            payload = (
                p.encode_celsius(self.temperature_c)
                + p.encode_celsius(self.setpoint_c)
                + bytes((int(self.enabled),))
            )
            return p.Status.ACK, payload
        return p.Status.UNKNOWN_OP, b""

    def is_enabled(self) -> bool:  # noqa: D102
        return self.enabled

    def _safe(self) -> None:
        self.enabled = False


class GripperSimulator(DeviceSimulator):
    """A two-finger gripper with an air-jet valve.

    The fingers take ``finger_travel_s`` to open or close; closing ends HOLDING if
    ``object_present`` is set (a ply between the fingers), else CLOSED_EMPTY. An air pulse
    opens the valve for its duration; ``air_pulses`` records the durations, s.

    Args:
        node_id: Node id.
        finger_travel_s: Time for a full finger stroke, s.
        max_air_pulse_s: Longest pulse the valve driver accepts, s.
        **kwargs: Passed to :class:`DeviceSimulator`.
    """

    device_type = p.DeviceType.GRIPPER
    actuating_ops = frozenset({p.Op.GRIPPER_OPEN, p.Op.GRIPPER_CLOSE, p.Op.GRIPPER_AIR_PULSE})

    def __init__(
        self,
        node_id: int,
        *,
        finger_travel_s: float = 0.15,
        max_air_pulse_s: float = 5.0,
        **kwargs: object,
    ) -> None:
        super().__init__(node_id, **kwargs)  # type: ignore[arg-type]
        self.finger_travel_s = float(finger_travel_s)
        self.max_air_pulse_s = float(max_air_pulse_s)
        self.object_present = False
        self.jammed = False
        self.fingers = p.FingerState.OPEN
        self.air_pulses: list[float] = []
        self._target = p.FingerState.OPEN
        self._motion_left_s = 0.0
        self._valve_left_s = 0.0

    @property
    def valve_open(self) -> bool:
        """Whether the air valve is open now."""
        return self._valve_left_s > 0

    def step(self, dt: float) -> None:  # noqa: D102
        self._valve_left_s = max(0.0, self._valve_left_s - dt)
        if self.fingers is p.FingerState.MOVING and not self.jammed:
            self._motion_left_s -= dt
            if self._motion_left_s <= 0:
                if self._target is p.FingerState.OPEN:
                    self.fingers = p.FingerState.OPEN
                elif self.object_present:
                    self.fingers = p.FingerState.HOLDING
                else:
                    self.fingers = p.FingerState.CLOSED_EMPTY

    def handle(self, req: p.Request) -> tuple[int, bytes]:  # noqa: D102
        if req.op in (p.Op.GRIPPER_OPEN, p.Op.GRIPPER_CLOSE):
            target = p.FingerState.OPEN if req.op == p.Op.GRIPPER_OPEN else p.FingerState.HOLDING
            already = (self.fingers is p.FingerState.OPEN) == (target is p.FingerState.OPEN)
            if not (already and self.fingers is not p.FingerState.MOVING):
                self._target = target
                self.fingers = p.FingerState.MOVING
                self._motion_left_s = self.finger_travel_s
            return p.Status.ACK, b""
        if req.op == p.Op.GRIPPER_READ:
            return p.Status.ACK, bytes((int(self.fingers), int(self.valve_open)))
        if req.op == p.Op.GRIPPER_AIR_PULSE:
            d = p.decode_ms(req.payload)
            if not 0 < d <= self.max_air_pulse_s:
                return p.Status.BAD_VALUE, b""
            if self.valve_open:
                return p.Status.BUSY, b""
            self._valve_left_s = d
            self.air_pulses.append(d)
            return p.Status.ACK, b""
        return p.Status.UNKNOWN_OP, b""

    def is_enabled(self) -> bool:  # noqa: D102
        return self.valve_open

    def _safe(self) -> None:
        # Fingers hold where they are: opening them would drop the ply.
        self._valve_left_s = 0.0


SIMULATORS: dict[p.DeviceType, type[DeviceSimulator]] = {
    p.DeviceType.HEATER: HeaterSimulator,
    p.DeviceType.GRIPPER: GripperSimulator,
}
