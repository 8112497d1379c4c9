"""CANopen device simulators: ``canopen`` LocalNodes with the shipped EDS files on a CAN bus.

Each simulator is a CANopen slave as the drivers meet one on hardware: NMT state machine with
boot-up, heartbeat producer (0x1017), SDO server, PDOs mapped by the host, EMCY producer, plus
the fault injection the tests need. They are test and demo fixtures: nothing in a driver
depends on them.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from drivers.canopen.options import EDS_DIR

log = logging.getLogger(__name__)

BOOT_UP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
_COMMAND_TO_STATE = {0x01: OPERATIONAL, 0x02: STOPPED, 0x80: PRE_OPERATIONAL}
#: The simulator's model and PDO loop period, s.
TICK_S = 0.002


class _SimNetwork(canopen.Network):
    """The simulator's side of the bus: drops frames while silenced, delays SDO answers."""

    NOTIFIER_CYCLE = 0.02

    def __init__(self, sim: DeviceSimulator) -> None:
        super().__init__()
        self._sim = sim

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:  # noqa: D102
        sim = self._sim
        if sim.silent or not sim.boots:
            return
        if can_id == 0x580 + sim.node_id and sim.sdo_delay_s > 0:
            timer = threading.Timer(sim.sdo_delay_s, self._send_late, (can_id, bytes(data)))
            timer.daemon = True
            timer.start()
            return
        try:
            super().send_message(can_id, data, remote)
        except (can.CanError, RuntimeError) as exc:
            log.debug("sim node %#04x: send failed: %s", sim.node_id, exc)

    def _send_late(self, can_id: int, data: bytes) -> None:
        if self.bus is not None and not self._sim.silent:
            try:
                super().send_message(can_id, data)
            except (can.CanError, RuntimeError):
                pass


class DeviceSimulator:
    """A CANopen slave in a background thread.

    Args:
        node_id: Node id, 1..127.
        channel: Bus channel (a virtual channel name by default).
        interface: python-can interface.
        eds: EDS file (default: the one shipped for this device).
        boots: False makes a device that never boots: it is on the bus but sends nothing.

    Attributes:
        nmt_state: The NMT state (``OPERATIONAL``, ...).
        nmt_log: Every NMT command received, in order.
        sdo_delay_s: Delay before each SDO answer, s (a slow or congested device).
        silent: Sends nothing at all (a device that lost power or its transceiver).
        heartbeat_stopped: Sends no heartbeat but still answers.
    """

    default_eds = ""

    def __init__(
        self,
        node_id: int,
        *,
        channel: str = "layup-sim",
        interface: str = "virtual",
        eds: str | Path | None = None,
        boots: bool = True,
    ) -> None:
        self.node_id = int(node_id)
        self.channel = channel
        self.interface = interface
        self.eds = Path(eds) if eds else EDS_DIR / self.default_eds
        self.boots = bool(boots)
        self.nmt_state = BOOT_UP
        self.nmt_log: list[int] = []
        self.sdo_delay_s = 0.0
        self.silent = False
        self.heartbeat_stopped = False
        self.emcy_sent: list[int] = []
        self._aborts: list[tuple[int, int | None, int]] = []
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.network: _SimNetwork | None = None
        self.node: canopen.LocalNode | None = None
        self._next_heartbeat = 0.0
        self._last_tpdo: bytes | None = None
        self._last_tpdo_t = 0.0
        self._rpdo_cob: int | None = None
        self._clock = time.monotonic()

    # -- running -------------------------------------------------------------------------

    def start(self) -> DeviceSimulator:
        """Join the bus, boot (send the boot-up) and start the device's thread."""
        if self._thread is not None:
            return self
        net = _SimNetwork(self)
        net.connect(interface=self.interface, channel=self.channel)
        node = canopen.LocalNode(self.node_id, str(self.eds))
        net.add_node(node)
        # The NMT slave and heartbeat are this simulator's, so that faults can be injected.
        net.unsubscribe(0, node.nmt.on_command)
        node._write_callbacks.remove(node.nmt.on_write)
        net.subscribe(0, self._on_nmt)
        node.add_write_callback(self._on_write)
        node.add_read_callback(self._on_read)
        self.network, self.node = net, node
        with self._lock:
            self._boot()
        self._stop.clear()
        self._clock = time.monotonic()
        self._thread = threading.Thread(
            target=self._run, name=f"canopen-sim-{self.node_id:#04x}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and leave the bus; harmless to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.network is not None:
            self.network.disconnect()
            self.network = None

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
        """Send nothing any more: no heartbeat, no SDO answer, no PDO, no EMCY."""
        self.silent = True

    def stop_heartbeat(self) -> None:
        """Keep answering SDOs and sending PDOs, but send no heartbeat."""
        self.heartbeat_stopped = True

    def resume(self) -> None:
        """Undo ``silence()`` and ``stop_heartbeat()``."""
        self.silent = False
        self.heartbeat_stopped = False

    def abort_next(self, index: int, subindex: int | None = None, code: int = 0x08000020) -> None:
        """Abort the next SDO transfer of ``index`` (any sub-index if None) with ``code``.

        The default code 0x08000020 is "data cannot be transferred or stored".
        """
        with self._lock:
            self._aborts.append((index, subindex, code))

    def send_emcy(self, code: int, register: int = 0x01, *, persist: bool = True) -> None:
        """Send an EMCY; with ``persist`` the error stays in 0x1001 until ``clear_fault()``."""
        with self._lock:
            if persist:
                self._set(0x1001, 0, register)
            self.emcy_sent.append(code)
            self._safe()
        assert self.node is not None
        self.node.emcy.send(code, register)

    def clear_fault(self) -> None:
        """Clear the error register and send the EMCY error reset (code 0)."""
        with self._lock:
            self._set(0x1001, 0, 0)
        assert self.node is not None
        self.node.emcy.reset()

    def send_error_frame(self, *, bus_off: bool = False) -> None:
        """Put a CAN error frame on the bus (bus-off if asked), as a controller reports one."""
        assert self.network is not None and self.network.bus is not None
        aid = 0x040 if bus_off else 0x004
        self.network.bus.send(can.Message(arbitration_id=aid, is_error_frame=True, dlc=8))

    # -- object dictionary ---------------------------------------------------------------

    def get(self, index: int, subindex: int = 0) -> Any:
        """A value of the device's object dictionary, decoded (no SDO, no fault injection)."""
        assert self.node is not None
        var = self._var(index, subindex)
        try:
            raw = self.node.data_store[index][subindex]
        except KeyError:
            value = var.value if var.value is not None else var.default
            return value
        return var.decode_raw(raw)

    def _set(self, index: int, subindex: int, value: Any) -> None:
        assert self.node is not None
        var = self._var(index, subindex)
        self.node.data_store.setdefault(index, {})[subindex] = var.encode_raw(value)

    def _var(self, index: int, subindex: int) -> ODVariable:
        assert self.node is not None
        obj = self.node.object_dictionary[index]
        return obj if isinstance(obj, ODVariable) else obj[subindex]

    def _take_abort(self, index: int, subindex: int) -> None:
        with self._lock:
            for i, (idx, sub, code) in enumerate(self._aborts):
                if idx == index and sub in (None, subindex):
                    del self._aborts[i]
                    raise SdoAbortedError(code)

    def _on_read(self, index: int, subindex: int, od: Any) -> None:
        self._take_abort(index, subindex)
        return None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        self._take_abort(index, subindex)
        with self._lock:
            self.on_write(index, subindex, od.decode_raw(data))

    # -- NMT and the thread --------------------------------------------------------------

    def _boot(self) -> None:
        assert self.node is not None
        # Reset communication: the communication objects return to their EDS defaults; the
        # error register (0x1001) reports the device's condition and survives it.
        for index in [i for i in self.node.data_store if 0x1001 < i < 0x2000]:
            del self.node.data_store[index]
        self.nmt_state = BOOT_UP
        self._last_tpdo = None
        self.network.send_message(0x700 + self.node_id, [BOOT_UP])
        self.nmt_state = PRE_OPERATIONAL
        self._next_heartbeat = time.monotonic()

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id) or not self.boots:
            return
        cmd = data[0]
        with self._lock:
            self.nmt_log.append(cmd)
            if cmd in (0x81, 0x82):
                self._boot()
            elif cmd in _COMMAND_TO_STATE:
                old, self.nmt_state = self.nmt_state, _COMMAND_TO_STATE[cmd]
                if self.nmt_state == OPERATIONAL and old != OPERATIONAL:
                    self._start_pdos()
                if self.nmt_state == STOPPED and old != STOPPED:
                    self._safe_on_stop()
            self._send_heartbeat()  # a state change is reported at once

    def _send_heartbeat(self) -> None:
        if self.heartbeat_stopped or self.network is None:
            return
        self.network.send_message(0x700 + self.node_id, [self.nmt_state])

    def _start_pdos(self) -> None:
        cob = self.get(0x1400, 1)
        self._rpdo_cob = None if cob & 0x80000000 else cob & 0x7FF
        if self._rpdo_cob is not None:
            assert self.network is not None
            self.network.subscribe(self._rpdo_cob, self._on_rpdo)
        self._last_tpdo = None

    def _mapping(self, base: int) -> list[tuple[int, int, ODVariable]]:
        out = []
        for i in range(1, self.get(base, 0) + 1):
            m = self.get(base, i)
            out.append((m >> 16, (m >> 8) & 0xFF, self._var(m >> 16, (m >> 8) & 0xFF)))
        return out

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        assert self.node is not None
        with self._lock:
            if self.nmt_state != OPERATIONAL or can_id != self._rpdo_cob:
                return
            offset = 0
            for index, sub, var in self._mapping(0x1600):
                size = len(var) // 8
                chunk = bytes(data[offset : offset + size])
                offset += size
                try:
                    self.node.set_data(index, sub, chunk)
                except SdoAbortedError as exc:  # the device refuses the value: it keeps its own
                    log.info(
                        "sim node %#04x: refused 0x%04X:%02X: %s", self.node_id, index, sub, exc
                    )

    def _tpdo_bytes(self) -> bytes:
        return b"".join(var.encode_raw(self.get(i, s)) for i, s, var in self._mapping(0x1A00))

    def _run(self) -> None:
        while not self._stop.wait(TICK_S):
            now = time.monotonic()
            with self._lock:
                dt, self._clock = now - self._clock, now
                self.step(dt)
                period_ms = self.get(0x1017, 0)
                if period_ms and now >= self._next_heartbeat:
                    self._next_heartbeat = now + period_ms / 1000.0
                    self._send_heartbeat()
                if self.nmt_state == OPERATIONAL and not self.get(0x1800, 1) & 0x80000000:
                    data = self._tpdo_bytes()
                    timer_s = self.get(0x1800, 5) / 1000.0
                    due = timer_s > 0 and now - self._last_tpdo_t >= timer_s
                    if data != self._last_tpdo or due:
                        self._last_tpdo, self._last_tpdo_t = data, now
                        assert self.network is not None
                        self.network.send_message(self.get(0x1800, 1) & 0x7FF, data)

    # -- device model (subclasses) -------------------------------------------------------

    def step(self, dt: float) -> None:
        """Advance the device model by ``dt`` seconds (lock held)."""

    def on_write(self, index: int, subindex: int, value: Any) -> None:
        """React to a write by SDO or RPDO before it is stored; raise SdoAbortedError to refuse."""

    def _safe(self) -> None:
        """Switch outputs off after a device error (lock held)."""

    def _safe_on_stop(self) -> None:
        """What NMT STOPPED does to the outputs (lock held)."""
        self._safe()


class HeaterSimulator(DeviceSimulator):
    """A CiA 404 hot-air heater controller with a first-order thermal response.

    With the output on, the air temperature relaxes exponentially to the set-point with time
    constant ``time_constant_s``; with it off, to ambient. Above ``over_temperature_c`` it
    switches off and sends EMCY 0x4210 (excess temperature).

    Args:
        node_id: Node id.
        time_constant_s: Thermal time constant, s.
        ambient_c: Ambient temperature, deg C.
        max_setpoint_c: Highest set-point the device accepts (0x2000:04), deg C.
        over_temperature_c: Trip temperature, deg C.
        **kwargs: Passed to :class:`DeviceSimulator`.
    """

    default_eds = "layup-heater-cia404.eds"

    def __init__(
        self,
        node_id: int,
        *,
        time_constant_s: float = 8.0,
        ambient_c: float = 21.0,
        max_setpoint_c: float = 120.0,
        over_temperature_c: float = 130.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(node_id, **kwargs)
        if not time_constant_s > 0:
            raise ValueError(f"time_constant_s must be positive, got {time_constant_s}")
        self.time_constant_s = float(time_constant_s)
        self.ambient_c = float(ambient_c)
        self.max_setpoint_c = float(max_setpoint_c)
        self.over_temperature_c = float(over_temperature_c)
        self.temperature_c = self.ambient_c

    def start(self) -> HeaterSimulator:  # noqa: D102
        super().start()
        with self._lock:
            self._set(0x2000, 1, round(self.ambient_c * 10))
            self._set(0x2000, 4, round(self.max_setpoint_c * 10))
            self._publish()
        return self

    @property
    def enabled(self) -> bool:
        """Whether the heating output is on."""
        return bool(self.get(0x2000, 2) & 1)

    @property
    def setpoint_c(self) -> float:
        """The set-point the device regulates to, deg C."""
        return self.get(0x2000, 1) / 10.0

    def step(self, dt: float) -> None:  # noqa: D102
        target = self.setpoint_c if self.enabled else self.ambient_c
        self.temperature_c += (target - self.temperature_c) * (
            1.0 - math.exp(-dt / self.time_constant_s)
        )
        if self.temperature_c > self.over_temperature_c and not self.get(0x2000, 3) & 0x02:
            self._set(0x2000, 3, 0x02)
            self._set(0x1001, 0, 0x09)  # generic + temperature
            self._safe()
            self.emcy_sent.append(0x4210)
            assert self.node is not None
            self.node.emcy.send(0x4210, 0x09)
        self._publish()

    def _publish(self) -> None:
        status = self.get(0x2000, 3) & ~0x01 | (0x01 if self.enabled else 0)
        self._set(0x2000, 3, status)
        self._set(0x7130, 1, max(-32768, min(32767, round(self.temperature_c * 10))))

    def on_write(self, index: int, subindex: int, value: Any) -> None:  # noqa: D102
        if index == 0x2000 and subindex == 1 and not 0 <= value <= self.get(0x2000, 4):
            raise SdoAbortedError(0x06090031)  # value of parameter written too high
        if index == 0x2000 and subindex == 2 and value & 1 and self.get(0x1001, 0):
            raise SdoAbortedError(0x08000022)  # not in the present device state: faulted

    def _safe(self) -> None:
        self._set(0x2000, 2, 0)


class GripperSimulator(DeviceSimulator):
    """A CiA 401 pneumatic parallel gripper with an air-jet valve on the same node.

    Output 0x6200:01 bit 0 drives the finger valve (1 closes). The fingers take
    ``finger_travel_s`` for a full stroke; closing on a ply (``object_present``) stops them in
    the grip window. Inputs 0x6000:01: bit 0 fingers open, bit 1 fingers closed on nothing,
    bit 2 ply gripped, bit 3 air valve open. A changed pulse request counter (0x2100:02)
    opens the air valve (0x6200:02 bit 0) for 0x2100:01 ms, and the device closes it itself;
    ``air_pulses`` records the durations, s. ``jammed`` stops the fingers where they are.

    Args:
        node_id: Node id.
        finger_travel_s: Time for a full finger stroke, s.
        max_air_pulse_s: Longest pulse the valve driver accepts, s.
        **kwargs: Passed to :class:`DeviceSimulator`.
    """

    default_eds = "layup-gripper-cia401.eds"
    GRIP_WINDOW = 0.8  # finger position where a ply stops them (0 open, 1 closed)

    def __init__(
        self,
        node_id: int,
        *,
        finger_travel_s: float = 0.15,
        max_air_pulse_s: float = 5.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(node_id, **kwargs)
        self.finger_travel_s = float(finger_travel_s)
        self.max_air_pulse_s = float(max_air_pulse_s)
        self.object_present = False
        self.jammed = False
        self.position = 0.0
        self.air_pulses: list[float] = []
        self._valve_left_s = 0.0

    def start(self) -> GripperSimulator:  # noqa: D102
        super().start()
        with self._lock:
            self._publish()
        return self

    @property
    def valve_open(self) -> bool:
        """Whether the air valve is open now."""
        return self._valve_left_s > 0

    @property
    def closing(self) -> bool:
        """Whether the finger valve is set to close."""
        return bool(self.get(0x6200, 1) & 1)

    def step(self, dt: float) -> None:  # noqa: D102
        self._valve_left_s = max(0.0, self._valve_left_s - dt)
        if not self.jammed and self.finger_travel_s > 0:
            rate = dt / self.finger_travel_s
            if self.closing:
                stop = self.GRIP_WINDOW if self.object_present else 1.0
                self.position = (
                    min(stop, self.position + rate) if self.position < stop else (self.position)
                )
            else:
                self.position = max(0.0, self.position - rate)
        self._publish()

    def _publish(self) -> None:
        di = 0
        if self.position <= 0.0:
            di |= 0x01
        if self.position >= 1.0:
            di |= 0x02
        if self.closing and self.object_present and self.position >= self.GRIP_WINDOW:
            di |= 0x04
        if self.valve_open:
            di |= 0x08
        self._set(0x6000, 1, di)
        self._set(0x6200, 2, 1 if self.valve_open else 0)

    def on_write(self, index: int, subindex: int, value: Any) -> None:  # noqa: D102
        if index == 0x2100 and subindex == 2 and value != self.get(0x2100, 2):
            ms = self.get(0x2100, 1)
            if self.valve_open or not 0 < ms <= self.max_air_pulse_s * 1000:
                return  # not acknowledged: the host sees no new acknowledge count
            self._valve_left_s = ms / 1000.0
            self.air_pulses.append(ms / 1000.0)
            self._set(0x2100, 3, value)

    def _safe(self) -> None:
        self._valve_left_s = 0.0

    def _safe_on_stop(self) -> None:
        # CiA 401 error behaviour: each output whose error-mode bit (0x6206) is set takes its
        # error value (0x6207); the others keep their state.
        for sub in (1, 2):
            mode, value = self.get(0x6206, sub), self.get(0x6207, sub)
            if sub == 1 and mode & 1:
                self._set(0x6200, 1, (self.get(0x6200, 1) & ~1) | (value & 1))
            if sub == 2 and mode & 1 and not value & 1:
                self._valve_left_s = 0.0
