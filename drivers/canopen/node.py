"""Host side of one CANopen device: NMT start-up, heartbeat watchdog, EMCY, SDO and PDO access.

It owns the bus connection (a ``canopen.Network``), the watchdog thread and, when asked, the
in-process device simulator. It knows no device semantics (heater, gripper) and, once a fault
is declared, sends nothing further to the device until the next start-up.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import can
import canopen
from canopen.objectdictionary import ObjectDictionary, ODVariable
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from cell.hal.errors import (
    BusError,
    CommandRejected,
    DeviceFault,
    DeviceTimeout,
    DriverOptionError,
    HalError,
)
from drivers.canopen.options import Entry, NodeOptions, load_eds, resolve_eds

log = logging.getLogger(__name__)

#: NMT command specifiers (CiA 301).
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x82
#: NMT states as a heartbeat reports them.
BOOT_UP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
STATE_NAMES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}
#: SocketCAN's error-class bit for bus-off in an error frame's identifier.
CAN_ERR_BUSOFF = 0x040
#: Error frames tolerated within one second before the bus is declared faulty.
MAX_ERROR_FRAMES_PER_S = 20
#: The watchdog looks this many times per consumer time: loss is declared at most
#: 1/WATCHDOG_TICKS of it early, never late.
WATCHDOG_TICKS = 20

DEVICE_TYPE = Entry(0x1000, 0, "device type")
ERROR_REGISTER = Entry(0x1001, 0, "error register")
PRODUCER_HEARTBEAT = Entry(0x1017, 0, "producer heartbeat time")
PRODUCT_CODE = Entry(0x1018, 2, "identity: product code")
REVISION = Entry(0x1018, 3, "identity: revision number")
#: Entries every driver of this package uses (the PDO parameters are checked by their users).
COMMON_ENTRIES = (
    DEVICE_TYPE,
    ERROR_REGISTER,
    PRODUCER_HEARTBEAT,
    PRODUCT_CODE,
    REVISION,
    Entry(0x1400, 1, "RPDO1 COB-ID"),
    Entry(0x1400, 2, "RPDO1 transmission type"),
    Entry(0x1600, 0, "RPDO1 number of mapped objects"),
    Entry(0x1800, 1, "TPDO1 COB-ID"),
    Entry(0x1800, 2, "TPDO1 transmission type"),
    Entry(0x1800, 5, "TPDO1 event timer"),
    Entry(0x1A00, 0, "TPDO1 number of mapped objects"),
)


def emcy_error(label: str, node_id: int, code: int, register: int, desc: str) -> HalError:
    """The HAL error an EMCY code stands for, with the code in its message.

    Communication errors (0x8xxx) are bus errors; every other class (current, voltage,
    temperature, hardware, software, device specific) is a fault of the device itself.
    """
    text = (
        f"{label}: node {node_id:#04x} sent EMCY 0x{code:04X} ({desc or 'unclassified'}), "
        f"error register 0x{register:02X}"
    )
    return BusError(text) if code & 0xF000 == 0x8000 else DeviceFault(text)


class _Network(canopen.Network):
    """A ``canopen.Network`` that refuses to send once its owner has silenced it."""

    NOTIFIER_CYCLE = 0.02  # bounds how long closing waits for the receive thread

    def __init__(self, owner: CanOpenNode) -> None:
        super().__init__()
        self._owner = owner

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:  # noqa: D102
        self._owner._gate()
        try:
            super().send_message(can_id, data, remote)
        except (can.CanError, RuntimeError) as exc:  # RuntimeError: the bus is gone
            o = self._owner.options
            err = BusError(
                f"{self._owner.label}: send of 0x{can_id:03X} failed on "
                f"{o.interface}:{o.channel}: {exc}"
            )
            self._owner.declare(err)
            raise err from exc


class _BusListener(can.Listener):
    """Sees what ``canopen`` drops: error frames, and a receive thread that failed."""

    def __init__(self, owner: CanOpenNode) -> None:
        self.owner = owner

    def on_message_received(self, msg: can.Message) -> None:  # noqa: D102
        if msg.is_error_frame:
            self.owner._on_error_frame(msg)

    def on_error(self, exc: Exception) -> None:  # noqa: D102
        self.owner.declare(BusError(f"{self.owner.label}: receive failed: {exc}"))


class CanOpenNode:
    """One CANopen device seen from the host.

    Args:
        label: Name used in messages (the device's name).
        options: Validated bus, node and timing options.
        od: The device's object dictionary, from its EDS.
        profile: The CiA device profile number expected in 0x1000 (401, 404, ...).
        on_fault: Called once per fault, from any thread, when a fault is declared.
        make_simulator: Builds the in-process simulator when ``options.simulate`` is set.
    """

    def __init__(
        self,
        label: str,
        options: NodeOptions,
        od: ObjectDictionary,
        profile: int,
        on_fault: Callable[[HalError], None],
        make_simulator: Callable[[], Any] | None = None,
    ) -> None:
        self.label = label
        self.options = options
        self.od = od
        self.profile = profile
        self._on_fault = on_fault
        self._make_simulator = make_simulator
        self.simulator: Any = None
        self.network: _Network | None = None
        self.node: canopen.RemoteNode | None = None
        self._lock = threading.Lock()
        self._silenced = True  # nothing is sent before start-up or after a fault
        self._fault: HalError | None = None
        self._supervising = False
        self._last_heartbeat: float | None = None
        self._nmt_state: int | None = None
        self._heartbeat_seen = threading.Condition()
        self._booted = False
        self._error_frames: list[float] = []
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._tpdo_seq = 0
        self._tpdo_mapped = False
        self._tpdo_values: tuple[Any, ...] | None = None
        self._tpdo_changed = threading.Condition()
        self.product_code: int | None = None
        self.revision: int | None = None
        #: Age of the last heartbeat when its loss was declared, s (for reports and tests).
        self.last_loss_age_s: float | None = None

    @property
    def node_id(self) -> int:
        """The device's node id."""
        return self.options.node_id

    @property
    def fault(self) -> HalError | None:
        """The fault that silenced the link, if any."""
        return self._fault

    # -- connection ----------------------------------------------------------------------

    def open(self) -> None:
        """Start the simulator if asked, open the bus and subscribe to the device's messages.

        Raises:
            BusError: The bus cannot be opened.
        """
        o = self.options
        if o.simulate and self.simulator is None and self._make_simulator is not None:
            self.simulator = self._make_simulator().start()
        net = _Network(self)
        net.listeners.append(_BusListener(self))
        kwargs = {"bitrate": o.bitrate} if o.bitrate else {}
        try:
            net.connect(interface=o.interface, channel=o.channel, **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise BusError(
                f"{self.label}: cannot open CAN interface {o.interface!r} channel {o.channel!r}: "
                f"{exc}"
            ) from exc
        self.network = net
        node = canopen.RemoteNode(o.node_id, self.od)
        node.sdo.RESPONSE_TIMEOUT = o.response_timeout_s
        node.sdo.MAX_RETRIES = 1  # one attempt: a late answer is a fault, not a retry
        net.add_node(node)
        node.emcy.add_callback(self._on_emcy)
        net.subscribe(0x700 + o.node_id, self._on_heartbeat)
        self.node = node
        self._stop.clear()
        self._watchdog = threading.Thread(
            target=self._watch, name=f"canopen-watchdog-{self.label}", daemon=True
        )
        self._watchdog.start()

    def start_up(self, configure: Callable[[], None]) -> None:
        """Bring the device to OPERATIONAL the CiA 302 way, and start supervising it.

        Reset communication and wait for the boot-up; check the device profile and read the
        identity; set the heartbeat producer time and run ``configure`` (PDO mapping, device
        parameters), every write confirmed by reading it back; then NMT start and wait for
        the heartbeat to say OPERATIONAL.

        Raises:
            DeviceTimeout: No boot-up, or no OPERATIONAL heartbeat, within ``connect_timeout_s``;
                or an SDO transfer went unanswered.
            CommandRejected: The device aborted an SDO transfer (the abort code is named).
            DeviceFault: The device reports an error in its error register.
            HalError: The device at this node id has another profile.
        """
        o = self.options
        with self._lock:
            self._fault = None
            self._silenced = False
            self._supervising = False
        self._booted = False
        self._tpdo_mapped = False
        with self._tpdo_changed:
            self._tpdo_values, self._tpdo_seq = None, 0
        try:
            self.nmt(NMT_RESET_COMMUNICATION)
            if not self._wait_heartbeat(lambda: self._booted, o.connect_timeout_s):
                raise DeviceTimeout(
                    f"{self.label}: node {o.node_id:#04x} on {o.interface}:{o.channel} sent no "
                    f"boot-up within {o.connect_timeout_s:g} s of an NMT reset; check power, "
                    "wiring, termination, bit rate and the node_id"
                )
            self._check_profile()
            self.product_code = self.read(PRODUCT_CODE)
            self.revision = self.read(REVISION)
            register = self.read(ERROR_REGISTER)
            if register:
                raise DeviceFault(
                    f"{self.label}: node {o.node_id:#04x} reports error register "
                    f"0x{register:02X}; clear the device's fault first"
                )
            self.write(PRODUCER_HEARTBEAT, o.producer_time_ms)
            configure()
            self.nmt(NMT_START)
            if not self._wait_heartbeat(
                lambda: self._nmt_state == OPERATIONAL, o.connect_timeout_s
            ):
                raise DeviceTimeout(
                    f"{self.label}: node {o.node_id:#04x} did not report OPERATIONAL within "
                    f"{o.connect_timeout_s:g} s of NMT start (state {self._state_name()})"
                )
            with self._lock:
                self._last_heartbeat = time.monotonic()
                self._supervising = True
            if self._tpdo_mapped and (
                self.wait_state(lambda v: True, after=0, timeout_s=o.connect_timeout_s) is None
            ):
                raise DeviceTimeout(
                    f"{self.label}: node {o.node_id:#04x} is OPERATIONAL but sent no TPDO within "
                    f"{o.connect_timeout_s:g} s; check its PDO configuration"
                )
        except BaseException as exc:
            with self._lock:  # a failed start-up leaves the link as quiet as a faulted one
                self._silenced = True
                if self._fault is None and isinstance(exc, HalError):
                    self._fault = exc
            raise

    def release(self) -> None:
        """Leave the device on purpose: PRE-OPERATIONAL (PDOs stop), then STOPPED."""
        if self._silenced:
            return
        with self._lock:
            self._supervising = False
        try:
            self.nmt(NMT_PRE_OPERATIONAL)
            self.nmt(NMT_STOP)
        except HalError as exc:  # leaving anyway
            log.warning("%s: release failed: %s", self.label, exc)
        with self._lock:
            self._silenced = True

    def reopen(self) -> None:
        """Close the bus connection and open a fresh one (for ``recover()`` after any fault)."""
        self._close_bus()
        self.open()

    def close(self) -> None:
        """Stop the watchdog, close the bus and stop the simulator; harmless twice."""
        self._close_bus()
        if self.simulator is not None:
            self.simulator.stop()
            self.simulator = None

    def _close_bus(self) -> None:
        with self._lock:
            self._silenced = True
            self._supervising = False
        self._stop.set()
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join(timeout=2.0)
        self._watchdog = None
        if self.network is not None:
            try:
                self.network.disconnect()
            except Exception as exc:  # closing must go on whatever the bus says
                log.warning("%s: disconnect: %s", self.label, exc)
            self.network = None
            self.node = None

    # -- services ------------------------------------------------------------------------

    def nmt(self, command: int) -> None:
        """Send an NMT command to this node (nothing is sent once faulted)."""
        assert self.node is not None
        self.node.nmt.send_command(command)

    def read(self, entry: Entry) -> Any:
        """Upload one entry by SDO.

        Raises:
            CommandRejected: The device aborted the transfer; the device stays usable.
            DeviceTimeout: No answer within ``response_timeout_s``; a fault is declared.
        """
        return self._sdo(entry, None)

    def write(self, entry: Entry, value: Any) -> None:
        """Download one entry by SDO and confirm it by reading it back.

        Raises:
            CommandRejected: The device aborted a transfer, or read back another value.
            DeviceTimeout: No answer within ``response_timeout_s``; a fault is declared.
        """
        self._sdo(entry, value)
        back = self._sdo(entry, None)
        if back != value:
            raise CommandRejected(
                f"{self.label}: wrote {value!r} to {entry} of node {self.node_id:#04x}, "
                f"read back {back!r}"
            )

    def _sdo(self, entry: Entry, value: Any) -> Any:
        assert self.node is not None
        if isinstance(self.od[entry.index], ODVariable):
            var = self.node.sdo[entry.index]
        else:
            var = self.node.sdo[entry.index][entry.subindex]
        what = "write" if value is not None else "read"
        try:
            if value is None:
                return var.raw
            var.raw = value
            return None
        except SdoAbortedError as exc:
            raise CommandRejected(
                f"{self.label}: node {self.node_id:#04x} refused to {what} {entry}: SDO abort "
                f"0x{exc.code:08X} ({str(exc).split(', ', 1)[-1]})"
            ) from None
        except SdoCommunicationError as exc:
            if self._fault is not None:
                raise self._fault_copy() from None
            err = DeviceTimeout(
                f"{self.label}: no SDO answer from node {self.node_id:#04x} to {what} {entry} "
                f"within {self.options.response_timeout_s:g} s ({exc})"
            )
            self.declare(err)
            raise err from None

    # -- PDOs ----------------------------------------------------------------------------

    def map_pdos(
        self, rpdo: Sequence[Entry], tpdo: Sequence[Entry], *, event_timer_ms: int
    ) -> None:
        """Map RPDO1 (host -> device commands) and TPDO1 (device -> host state) by SDO.

        TPDO1 is sent on change and at least every ``event_timer_ms``; RPDO1 acts on receipt.
        The mapping and the communication parameters are confirmed by reading them back.
        """
        assert self.node is not None
        nid = self.node_id
        for pdo, entries, cob, trans in (
            (self.node.rpdo[1], rpdo, 0x200 + nid, 255),
            (self.node.tpdo[1], tpdo, 0x180 + nid, 254),
        ):
            pdo.clear()
            for e in entries:
                pdo.add_variable(e.index, e.subindex)
            pdo.cob_id = cob
            pdo.trans_type = trans
            if pdo is self.node.tpdo[1]:
                pdo.event_timer = event_timer_ms
            pdo.enabled = True
            try:
                pdo.save()
            except SdoAbortedError as exc:
                raise CommandRejected(
                    f"{self.label}: node {nid:#04x} refused the PDO mapping {pdo.name}: SDO "
                    f"abort 0x{exc.code:08X} ({str(exc).split(', ', 1)[-1]})"
                ) from None
            except SdoCommunicationError as exc:
                err = DeviceTimeout(f"{self.label}: no SDO answer mapping {pdo.name}: {exc}")
                self.declare(err)
                raise err from None
            base = pdo.map_array.od.index
            count = self.read(Entry(base, 0, f"{pdo.name} number of mapped objects"))
            mapped = [
                self.read(Entry(base, i, f"{pdo.name} entry {i}")) for i in range(1, count + 1)
            ]
            pairs = zip(entries, pdo.map, strict=True)
            want = [(e.index << 16) | (e.subindex << 8) | v.length for e, v in pairs]
            com = pdo.com_record.od.index
            params = [self.read(Entry(com, 1, "COB-ID")), self.read(Entry(com, 2, "trans. type"))]
            want_params = [cob, trans]
            if pdo is self.node.tpdo[1]:
                params.append(self.read(Entry(com, 5, "event timer")))
                want_params.append(event_timer_ms)
            if mapped != want or [params[0] & 0x9FFFFFFF, *params[1:]] != want_params:
                raise CommandRejected(
                    f"{self.label}: node {nid:#04x} kept {pdo.name} mapping "
                    f"{[hex(m) for m in mapped]} with parameters {params}, not "
                    f"{[hex(w) for w in want]} with {want_params}"
                )
        if self._on_tpdo not in self.node.tpdo[1].callbacks:
            self.node.tpdo[1].add_callback(self._on_tpdo)
        self._tpdo_mapped = True

    def send_rpdo(self, values: Sequence[Any]) -> int:
        """Send RPDO1 with ``values`` in mapping order; returns the TPDO count before sending."""
        assert self.node is not None
        pdo = self.node.rpdo[1]
        with self._tpdo_changed:
            seq = self._tpdo_seq
        for var, v in zip(pdo.map, values, strict=True):
            var.raw = v
        if self._silenced:
            raise self._fault_copy()
        pdo.transmit()
        return seq

    def state(self) -> tuple[Any, ...]:
        """The latest TPDO1 values in mapping order.

        Raises:
            HalError: The link is faulted, or no TPDO has arrived yet.
        """
        if self._fault is not None:
            raise self._fault_copy()
        values = self._tpdo_values
        if values is None:
            raise DeviceTimeout(f"{self.label}: node {self.node_id:#04x} has sent no TPDO yet")
        return values

    def wait_state(
        self, predicate: Callable[[tuple[Any, ...]], bool], *, after: int, timeout_s: float
    ) -> tuple[Any, ...] | None:
        """Wait for a TPDO newer than number ``after`` whose values satisfy ``predicate``.

        Returns:
            Those values, or ``None`` on timeout (the caller decides what that means).

        Raises:
            HalError: A fault was declared meanwhile.
        """
        deadline = time.monotonic() + timeout_s
        with self._tpdo_changed:
            while True:
                if self._fault is not None:
                    raise self._fault_copy()
                values = self._tpdo_values
                if self._tpdo_seq > after and values is not None and predicate(values):
                    return values
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._tpdo_changed.wait(left)

    def _on_tpdo(self, pdo: Any) -> None:
        values = tuple(var.raw for var in pdo.map)
        with self._tpdo_changed:
            self._tpdo_values = values
            self._tpdo_seq += 1
            self._tpdo_changed.notify_all()

    # -- faults --------------------------------------------------------------------------

    def declare(self, err: HalError) -> None:
        """Declare a fault: silence the link (nothing more is sent) and tell the owner once."""
        with self._lock:
            if self._fault is not None:
                return
            self._fault = err
            self._silenced = True
            self._supervising = False
        with self._tpdo_changed:
            self._tpdo_changed.notify_all()
        with self._heartbeat_seen:
            self._heartbeat_seen.notify_all()
        self._on_fault(err)

    def _gate(self) -> None:
        if self._silenced:
            raise self._fault_copy()

    def _fault_copy(self) -> HalError:
        fault = self._fault
        if fault is None:
            return HalError(f"{self.label}: node {self.node_id:#04x} is not started")
        # A fresh exception each time: re-raising one object keeps growing its traceback.
        return type(fault)(str(fault))

    def _check_profile(self) -> None:
        device_type = self.read(DEVICE_TYPE)
        if device_type & 0xFFFF != self.profile:
            raise HalError(
                f"{self.label}: node {self.node_id:#04x} is a CiA {device_type & 0xFFFF} device "
                f"(device type 0x{device_type:08X}), not CiA {self.profile}; check the node_id"
            )

    # -- receive side (network thread) ---------------------------------------------------

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not data:
            return
        state = data[0] & 0x7F
        now = time.monotonic()
        with self._heartbeat_seen:
            self._last_heartbeat = now
            self._nmt_state = state
            if state == BOOT_UP:
                self._booted = True
            self._heartbeat_seen.notify_all()
        if self._supervising and state != OPERATIONAL:
            self.declare(
                DeviceFault(
                    f"{self.label}: node {self.node_id:#04x} left OPERATIONAL (now "
                    f"{self._state_name()}); it was reset or stopped by someone else"
                )
            )

    def _on_emcy(self, entry: Any) -> None:
        if entry.code == 0:
            log.info("%s: EMCY error reset", self.label)
            return
        self.declare(
            emcy_error(self.label, self.node_id, entry.code, entry.register, entry.get_desc())
        )

    def _on_error_frame(self, msg: can.Message) -> None:
        now = time.monotonic()
        o = self.options
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self.declare(BusError(f"{self.label}: bus-off on {o.interface}:{o.channel}"))
            return
        self._error_frames = [t for t in self._error_frames if now - t < 1.0] + [now]
        log.warning("%s: CAN error frame %#x", self.label, msg.arbitration_id)
        if len(self._error_frames) > MAX_ERROR_FRAMES_PER_S:
            self.declare(
                BusError(
                    f"{self.label}: {len(self._error_frames)} CAN error frames within 1 s on "
                    f"{o.interface}:{o.channel}; check wiring and termination"
                )
            )

    def _wait_heartbeat(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._heartbeat_seen:
            while not predicate():
                if self._fault is not None:
                    raise self._fault_copy()
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._heartbeat_seen.wait(left)
        return True

    def _state_name(self) -> str:
        s = self._nmt_state
        return "none heard" if s is None else STATE_NAMES.get(s, f"0x{s:02X}")

    def _watch(self) -> None:
        consumer = self.options.heartbeat_consumer_s
        tick = consumer / WATCHDOG_TICKS
        while not self._stop.wait(tick):
            last = self._last_heartbeat
            if not self._supervising or last is None:
                continue
            age = time.monotonic() - last
            # Declared when the consumer time will have run out before the next look, so that
            # the loss is reported within the consumer time, not up to a tick after it.
            if age + tick > consumer:
                self.last_loss_age_s = age
                self.declare(
                    DeviceTimeout(
                        f"{self.label}: node {self.node_id:#04x} lost: no heartbeat within its "
                        f"consumer time of {consumer:g} s (last one {age:.3f} s ago)"
                    )
                )

    def describe(self) -> str:
        """Where the device is and what it said it is, for messages and self-tests."""
        o = self.options
        where = f"node {o.node_id:#04x} on {o.interface}:{o.channel}, CiA {self.profile}"
        if self.product_code is not None:
            where += f", product 0x{self.product_code:08X} rev 0x{self.revision or 0:08X}"
        if self.simulator is not None:
            where += " (simulated)"
        return where


def open_node(
    label: str,
    opts: NodeOptions,
    needed: tuple[Entry, ...],
    driver: str,
    profile: int,
    simulator: Callable[[], type],
    on_fault: Callable[[HalError], None],
) -> CanOpenNode:
    """A driver's node: its EDS found, read and checked for ``needed``; its simulator on demand.

    ``simulator`` returns the simulator class (imported only when a simulated bus is asked
    for); a simulator option it does not take is the config's ``simulator`` option's error.
    """
    path = resolve_eds(opts.eds)
    od = load_eds(path, opts.node_id, needed, driver)

    def make_simulator() -> Any:
        try:
            return simulator()(opts.node_id, channel=opts.channel, interface=opts.interface,
                               eds=path, **dict(opts.simulator))  # fmt: skip
        except TypeError as exc:
            raise DriverOptionError("simulator", f"bad simulator option: {exc}") from exc

    return CanOpenNode(label, opts, od, profile, on_fault, make_simulator)
