"""Host side of the layup frame protocol for one device node: handshake, requests, supervision.

It owns the bus connection and one thread that receives frames, watches the device heartbeat
and sends the host heartbeat. It knows no device semantics (heater, gripper) and, once a fault
is declared, sends nothing further until ``reconnect()``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from cell.hal.errors import (
    BusError,
    CommandRejected,
    DeviceFault,
    DeviceTimeout,
    DriverOptionError,
    HalError,
)
from drivers.can import protocol as p

log = logging.getLogger(__name__)

#: The device produces a heartbeat every period / HEARTBEAT_DIVISOR, and is declared lost once
#: LOSS_AFTER_MISSED of them in a row are missing: loss is then reported at most
#: (LOSS_AFTER_MISSED / HEARTBEAT_DIVISOR + 1 / SUPERVISION_TICKS) of a period after the device
#: fell silent (0.65 period), while two late frames still do not cause a false alarm.
HEARTBEAT_DIVISOR = 5
LOSS_AFTER_MISSED = 3
SUPERVISION_TICKS = 20


def check_bus_options(interface: str, channel: str) -> None:
    """Refuse an unknown interface, or a SocketCAN channel this machine does not have.

    Raises:
        DriverOptionError: Naming the bad option and the valid choices.
    """
    if interface not in can.VALID_INTERFACES:
        raise DriverOptionError(
            "interface",
            f"unknown CAN interface {interface!r}; python-can knows: "
            f"{', '.join(sorted(can.VALID_INTERFACES))}",
        )
    if not isinstance(channel, str) or not channel:
        raise DriverOptionError("channel", f"channel must be a non-empty string, got {channel!r}")
    if interface == "socketcan" and os.path.isdir("/sys/class/net"):
        if not os.path.exists(f"/sys/class/net/{channel}"):
            have = sorted(
                n
                for n in os.listdir("/sys/class/net")
                if _read(f"/sys/class/net/{n}/type") == "280"  # ARPHRD_CAN
            )
            raise DriverOptionError(
                "channel",
                f"CAN channel {channel!r} does not exist on this machine (CAN interfaces here: "
                f"{', '.join(have) or 'none'}); bring it up (ip link set {channel} up type can "
                "bitrate 500000) or use interface: virtual with simulate: true",
            )


def _read(path: str) -> str:
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return ""


@dataclass(frozen=True)
class Identity:
    """What a device said about itself at IDENTIFY."""

    device_type: p.DeviceType
    protocol_version: int
    firmware: int


class CanLink:
    """One device node on a CAN bus, seen from the host.

    Args:
        label: Name used in messages (the device's name).
        interface: python-can interface name (``socketcan``, ``virtual``, ``pcan``, ...).
        channel: Channel on that interface (``can0``, a virtual channel name, ...).
        node_id: The device's node id, 1..63.
        heartbeat_period_s: Supervision period: the device must be heard from at least this
            often; loss is reported within it.
        response_timeout_s: How long a request waits for its acknowledgement.
        connect_timeout_s: How long ``open()`` waits for the first heartbeat.
        on_fault: Called once, from any thread, when the link declares a fault.
        bitrate: Bus bit rate for interfaces that set it (not SocketCAN, which is set by ip).
    """

    def __init__(
        self,
        label: str,
        *,
        interface: str,
        channel: str,
        node_id: int,
        heartbeat_period_s: float,
        response_timeout_s: float,
        connect_timeout_s: float,
        on_fault: Callable[[HalError], None],
        bitrate: int | None = None,
    ) -> None:
        self.label = label
        self.interface = interface
        self.channel = channel
        self.node_id = node_id
        self.heartbeat_period_s = heartbeat_period_s
        self.response_timeout_s = response_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.bitrate = bitrate
        self._on_fault = on_fault
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._send_lock = threading.Lock()
        self._request_lock = threading.Lock()
        self._silenced = True  # nothing is sent before open() or after a fault
        self._fault: HalError | None = None
        self._pending: tuple[int, int] | None = None
        self._response: p.Response | None = None
        self._response_ready = threading.Event()
        self._seq = 0
        self._host_counter = 0
        self._last_heartbeat: float | None = None
        self._first_heartbeat = threading.Event()
        self._handshaking = False
        self._device_state: int | None = None
        self._device_faults = 0
        self._error_frames: list[float] = []
        self.max_error_frames_per_s = 20
        #: Latency from the last heartbeat to the declaration of its loss, s (for reports).
        self.last_loss_age_s: float | None = None

    # -- connection ----------------------------------------------------------------------

    def open(self, expected: p.DeviceType) -> Identity:
        """Open the bus, wait for the device, identify it and start supervising it.

        Raises:
            BusError: The bus cannot be opened.
            DeviceTimeout: The device does not send a heartbeat or does not answer.
            DeviceFault: The device reports a fault other than a lost host.
            HalError: The device is not of the ``expected`` type or protocol version.
        """
        kwargs = {"bitrate": self.bitrate} if self.bitrate else {}
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise BusError(
                f"{self.label}: cannot open CAN interface {self.interface!r} channel "
                f"{self.channel!r}: {exc}"
            ) from exc
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, name=f"can-link-{self.label}", daemon=True
        )
        self._thread.start()
        return self._handshake(expected)

    def reconnect(self, expected: p.DeviceType) -> Identity:
        """Clear a declared fault and run the handshake again (for ``recover()``)."""
        if self._bus is None or self._thread is None or not self._thread.is_alive():
            self.close()
            return self.open(expected)
        return self._handshake(expected)

    def _handshake(self, expected: p.DeviceType) -> Identity:
        self._first_heartbeat.clear()
        self._fault = None
        # While connecting, a FAULT heartbeat is the handshake's to judge (a lost host is
        # cleared), not a fault of the running link.
        self._handshaking = True
        try:
            if not self._first_heartbeat.wait(self.connect_timeout_s):
                raise DeviceTimeout(
                    f"{self.label}: no heartbeat from node {self.node_id:#04x} on "
                    f"{self.interface}:{self.channel} within {self.connect_timeout_s:g} s; "
                    "check power, wiring, termination and the node_id"
                )
            if self._fault is not None:  # e.g. bus-off while waiting
                raise self._fault_copy()
            self._silenced = False
            ident = self._identify(expected)
            faults = p.FaultFlag(self._device_faults)
            if faults & ~p.FaultFlag.HOST_LOST:
                raise DeviceFault(f"{self.label}: device reports faults {faults!r}; fix them first")
            if self._device_state == p.NodeState.FAULT or faults:
                # A lost host is this host coming back: clearing it is what reconnecting means.
                log.warning("%s: device had lost its host before; clearing", self.label)
                self.request(p.Op.CLEAR_FAULT)
            producer_s = self.heartbeat_period_s / HEARTBEAT_DIVISOR
            self.request(
                p.Op.CONFIGURE_HEARTBEAT,
                p.encode_ms(producer_s) + p.encode_ms(self.heartbeat_period_s),
            )
            self._last_heartbeat = time.monotonic()
            return ident
        except BaseException as exc:
            # A failed handshake leaves the link as quiet as a faulted one.
            with self._send_lock:
                self._silenced = True
                if self._fault is None and isinstance(exc, HalError):
                    self._fault = exc
            raise
        finally:
            self._handshaking = False

    def _identify(self, expected: p.DeviceType) -> Identity:
        r = self.request(p.Op.IDENTIFY)
        if r.payload[0] != expected:
            try:
                what = p.DeviceType(r.payload[0]).name.lower()
            except ValueError:
                what = f"unknown (type {r.payload[0]})"
            raise HalError(
                f"{self.label}: node {self.node_id:#04x} is a {what} device, not a "
                f"{expected.name.lower()}; check the node_id"
            )
        ident = Identity(expected, r.payload[1], int.from_bytes(r.payload[2:4], "little"))
        if ident.protocol_version != p.PROTOCOL_VERSION:
            raise HalError(
                f"{self.label}: device speaks protocol version {ident.protocol_version}, this "
                f"driver speaks {p.PROTOCOL_VERSION}; update the device firmware or the driver"
            )
        return ident

    def release(self) -> None:
        """Tell the device the host is leaving on purpose, so its guard does not trip."""
        if not self._silenced:
            try:
                self.request(
                    p.Op.CONFIGURE_HEARTBEAT,
                    p.encode_ms(self.heartbeat_period_s / HEARTBEAT_DIVISOR) + p.encode_ms(0),
                )
            except HalError as exc:  # leaving anyway; the device's guard makes it safe
                log.warning("%s: release failed: %s", self.label, exc)

    def close(self) -> None:
        """Stop the thread and release the bus; harmless to call twice."""
        self._silenced = True
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except can.CanError as exc:
                log.warning("%s: bus shutdown: %s", self.label, exc)
            self._bus = None

    # -- requests ------------------------------------------------------------------------

    @property
    def fault(self) -> HalError | None:
        """The fault that silenced the link, if any."""
        return self._fault

    def request(self, op: int, payload: bytes = b"") -> p.Response:
        """Send one request and wait for its acknowledgement.

        Returns:
            The device's ACK response.

        Raises:
            DeviceTimeout: No answer within ``response_timeout_s`` (the link is then faulted).
            CommandRejected: The device answered with a negative acknowledgement.
            HalError: The link is faulted (nothing is sent) or the bus failed.
        """
        with self._request_lock:
            self._seq = (self._seq + 1) & 0xFF
            seq = self._seq
            self._response = None
            self._response_ready.clear()
            self._pending = (int(op), seq)
            try:
                self._send(p.Request(self.node_id, int(op), seq, payload).to_message())
                answered = self._response_ready.wait(self.response_timeout_s)
            finally:
                self._pending = None
            if self._fault is not None and (not answered or self._response is None):
                raise self._fault_copy()
            if not answered or self._response is None:
                err = DeviceTimeout(
                    f"{self.label}: no answer to {p.Op(op).name} from node {self.node_id:#04x} "
                    f"within {self.response_timeout_s:g} s"
                )
                self._declare(err)
                raise err
            resp = self._response
        if resp.status != p.Status.ACK:
            try:
                why = p.Status(resp.status).name
            except ValueError:
                why = f"status {resp.status}"
            raise CommandRejected(f"{self.label}: device refused {p.Op(op).name}: {why}")
        return resp

    def _send(self, msg: can.Message) -> None:
        with self._send_lock:
            if self._silenced or self._bus is None:
                raise self._fault_copy()
            try:
                self._bus.send(msg, timeout=self.response_timeout_s)
                return
            except can.CanError as exc:
                err = BusError(
                    f"{self.label}: send failed on {self.interface}:{self.channel}: {exc}"
                )
                first = self._silence_locked(err)
        if first:
            self._on_fault(err)
        raise err

    def _fault_copy(self) -> HalError:
        fault = self._fault
        if fault is None:
            return HalError(f"{self.label}: link is not open")
        # A fresh exception each time: re-raising one object keeps growing its traceback.
        return type(fault)(str(fault))

    # -- faults --------------------------------------------------------------------------

    def _declare(self, err: HalError) -> None:
        with self._send_lock:
            first = self._silence_locked(err)
        # The owner is told outside the send lock: it may take its own locks, and a thread
        # waiting to send under them must not be able to block this one.
        if first:
            self._on_fault(err)

    def _silence_locked(self, err: HalError) -> bool:
        # Under the send lock: once silenced is set, no frame can be on its way out.
        if self._silenced and self._fault is not None:
            return False
        self._silenced = True
        self._fault = err
        self._response_ready.set()  # a waiting request fails now, not at its timeout
        return True

    # -- the thread ----------------------------------------------------------------------

    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        tick = self.heartbeat_period_s / SUPERVISION_TICKS
        host_period = self.heartbeat_period_s / HEARTBEAT_DIVISOR
        loss_after = LOSS_AFTER_MISSED * host_period
        next_host_beat = time.monotonic()
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=tick)
            except (can.CanError, OSError) as exc:
                self._declare(BusError(f"{self.label}: receive failed: {exc}"))
                return
            now = time.monotonic()
            if msg is not None:
                self._handle(msg, now)
            if self._silenced:
                continue
            last = self._last_heartbeat
            if last is not None and now - last > loss_after:
                self.last_loss_age_s = now - last
                self._declare(
                    DeviceTimeout(
                        f"{self.label}: node {self.node_id:#04x} lost: no heartbeat for "
                        f"{now - last:.3f} s (supervision period {self.heartbeat_period_s:g} s)"
                    )
                )
                continue
            if now >= next_host_beat:
                next_host_beat = now + host_period
                self._host_counter = (self._host_counter + 1) & 0xFF
                try:
                    self._send(p.host_heartbeat(self.node_id, self._host_counter))
                except HalError:
                    continue  # already declared by _send

    def _handle(self, msg: can.Message, now: float) -> None:
        if msg.is_error_frame:
            self._on_error_frame(msg, now)
            return
        aid = msg.arbitration_id
        if aid == p.HEARTBEAT_BASE + self.node_id:
            hb = p.Heartbeat.from_message(msg)
            self._last_heartbeat = now
            self._device_state = hb.state
            self._device_faults = hb.faults
            self._first_heartbeat.set()
            if hb.state == p.NodeState.FAULT and not (self._silenced or self._handshaking):
                self._declare(
                    DeviceFault(f"{self.label}: device reports a fault: {p.FaultFlag(hb.faults)!r}")
                )
        elif aid == p.RESPONSE_BASE + self.node_id:
            resp = p.Response.from_message(msg)
            if self._pending == (resp.op, resp.seq):
                self._response = resp
                self._response_ready.set()
            else:
                log.debug("%s: ignoring stale response %s", self.label, resp)

    def _on_error_frame(self, msg: can.Message, now: float) -> None:
        if msg.arbitration_id & p.CAN_ERR_BUSOFF:
            self._declare(BusError(f"{self.label}: bus-off on {self.interface}:{self.channel}"))
            return
        self._error_frames = [t for t in self._error_frames if now - t < 1.0] + [now]
        log.warning("%s: CAN error frame %#x", self.label, msg.arbitration_id)
        if len(self._error_frames) > self.max_error_frames_per_s:
            self._declare(
                BusError(
                    f"{self.label}: {len(self._error_frames)} CAN error frames within 1 s on "
                    f"{self.interface}:{self.channel}; check wiring and termination"
                )
            )
