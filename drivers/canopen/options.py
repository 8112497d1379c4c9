"""Driver options of a CANopen device and the EDS file behind them, validated before connecting.

Everything a configuration can get wrong without a device on the bus (node id, bus, timing,
a missing EDS, an EDS without an object the driver needs) is refused here, naming the option.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import canopen
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable

from cell.hal.errors import DriverOptionError
from drivers.can.link import check_bus_options

#: The EDS files that ship with the project; a bare file name in ``eds:`` is looked up here.
EDS_DIR = Path(__file__).resolve().parent / "eds"

MIN_NODE_ID, MAX_NODE_ID = 1, 127


@dataclass(frozen=True)
class Entry:
    """One object-dictionary entry a driver reads or writes.

    Attributes:
        index: Object index.
        subindex: Sub-index (0 for a plain variable).
        name: What it is, for messages and docs.
    """

    index: int
    subindex: int
    name: str

    def __str__(self) -> str:
        return f"0x{self.index:04X}:{self.subindex:02X} ({self.name})"


def resolve_eds(value: Any) -> Path:
    """The EDS file named by the ``eds`` option: a path, or a bare name under ``EDS_DIR``.

    Raises:
        DriverOptionError: The file does not exist; the message lists the shipped EDS files.
    """
    if not isinstance(value, (str, Path)) or not str(value):
        raise DriverOptionError("eds", f"eds must name an EDS file, got {value!r}")
    path = Path(value).expanduser()
    candidates = (
        [path] if path.is_absolute() or path.parent != Path(".") else [path, EDS_DIR / path]
    )
    for c in candidates:
        if c.is_file():
            return c
    shipped = ", ".join(sorted(p.name for p in EDS_DIR.glob("*.eds"))) or "none"
    raise DriverOptionError(
        "eds",
        f"EDS file {str(value)!r} not found; give a path to the device's EDS or one shipped "
        f"in {EDS_DIR} ({shipped})",
    )


def load_eds(path: Path, node_id: int, needed: tuple[Entry, ...], driver: str) -> ObjectDictionary:
    """Parse an EDS file and check it has every entry the driver needs.

    Raises:
        DriverOptionError: The file cannot be parsed, or lacks one of ``needed``.
    """
    try:
        od = canopen.import_od(str(path), node_id)
    except Exception as exc:  # the parser raises whatever its input provokes
        raise DriverOptionError(
            "eds", f"EDS file {str(path)!r} cannot be read: {type(exc).__name__}: {exc}"
        ) from None
    for entry in needed:
        obj = od.get(entry.index)
        if isinstance(obj, (ODRecord, ODArray)):
            obj = obj.get(entry.subindex) if entry.subindex in obj.subindices else None
        elif isinstance(obj, ODVariable) and entry.subindex != 0:
            obj = None
        if obj is None:
            raise DriverOptionError(
                "eds",
                f"EDS file {path.name!r} lacks object {entry}, which driver {driver} needs; "
                "name the EDS of a device with that object, or the driver's profile EDS "
                "shipped in drivers/canopen/eds/",
            )
    return od


@dataclass(frozen=True)
class NodeOptions:
    """Validated options of one CANopen device (the ``options:`` of a cell-config device).

    Attributes:
        interface: python-can interface name (``socketcan``, ``pcan``, ``virtual``, ...).
        channel: Channel on that interface (``can0``, ...).
        node_id: The device's CANopen node id, 1..127.
        eds: EDS file describing the device (a path, or a name shipped in ``EDS_DIR``).
        heartbeat_consumer_s: Consumer time, s: the device is declared lost when no heartbeat
            came for this long. Its producer time (0x1017) is set to a quarter of it.
        response_timeout_s: How long an SDO transfer or a PDO command's confirmation waits, s.
        connect_timeout_s: How long start-up waits for the boot-up and for OPERATIONAL, s.
        bitrate: Bit rate, bit/s, for interfaces that set it (SocketCAN sets it with ``ip``).
        simulate: Start the device simulator on the bus (virtual interface only).
        simulator: Keyword options of the simulator.
    """

    interface: str
    channel: str
    node_id: int
    eds: str
    heartbeat_consumer_s: float = 0.5
    response_timeout_s: float = 0.1
    connect_timeout_s: float = 1.0
    bitrate: int | None = None
    simulate: bool = False
    simulator: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_bus_options(self.interface, self.channel)
        nid = self.node_id
        if (
            isinstance(nid, bool)
            or not isinstance(nid, int)
            or not MIN_NODE_ID <= nid <= MAX_NODE_ID
        ):
            raise DriverOptionError(
                "node_id",
                f"CANopen node_id must be an integer in {MIN_NODE_ID}..{MAX_NODE_ID}, got {nid!r}; "
                "use the id set on the device (its DIP switches or LSS)",
            )
        for key, lo, hi in (
            ("heartbeat_consumer_s", 0.02, 60.0),
            ("response_timeout_s", 0.005, 5.0),
            ("connect_timeout_s", 0.01, 60.0),
        ):
            v = getattr(self, key)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not (ok and lo <= v <= hi):
                raise DriverOptionError(key, f"{key} must be in [{lo:g}, {hi:g}] s, got {v!r}")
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

    @property
    def producer_time_ms(self) -> int:
        """Heartbeat producer time written to the device's 0x1017, ms."""
        return max(1, int(self.heartbeat_consumer_s * 1000 / 4))
