"""The layup device frame protocol (see docs/can-protocol.md): identifiers, opcodes, codecs.

Pure encoding and decoding of 8-byte classic CAN frames; no bus, no threads, no timing.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

import can

PROTOCOL_VERSION = 1

REQUEST_BASE = 0x600  # host -> device, 0x600 + node
RESPONSE_BASE = 0x580  # device -> host, 0x580 + node
HEARTBEAT_BASE = 0x700  # device -> host, 0x700 + node
HOST_HEARTBEAT_BASE = 0x740  # host -> device, 0x740 + node

MIN_NODE_ID = 1
MAX_NODE_ID = 0x3F  # 0x740 + node must not reach the next base

#: Bit of a SocketCAN error frame's identifier that reports bus-off (linux/can/error.h).
CAN_ERR_BUSOFF = 0x040


class DeviceType(enum.IntEnum):
    """Device type reported by IDENTIFY."""

    HEATER = 1
    GRIPPER = 2


class Op(enum.IntEnum):
    """Request opcodes."""

    IDENTIFY = 0x01
    CONFIGURE_HEARTBEAT = 0x02
    CLEAR_FAULT = 0x03
    HEATER_ENABLE = 0x10
    HEATER_SETPOINT = 0x11
    HEATER_READ = 0x12
    GRIPPER_OPEN = 0x20
    GRIPPER_CLOSE = 0x21
    GRIPPER_READ = 0x22
    GRIPPER_AIR_PULSE = 0x23


class Status(enum.IntEnum):
    """Response status byte: 0 acknowledges, anything else is a negative acknowledgement."""

    ACK = 0
    UNKNOWN_OP = 1
    BAD_VALUE = 2
    BUSY = 3
    FAULT = 4


class NodeState(enum.IntEnum):
    """Device state carried by its heartbeat."""

    BOOT = 0
    READY = 1
    ENABLED = 2
    FAULT = 3


class FaultFlag(enum.IntFlag):
    """Fault flags carried by the heartbeat."""

    NONE = 0
    HOST_LOST = 0x01
    OVER_TEMPERATURE = 0x02
    SENSOR = 0x04
    MECHANICAL = 0x08


class FingerState(enum.IntEnum):
    """Finger state reported by GRIPPER_READ."""

    OPEN = 0
    CLOSED_EMPTY = 1
    HOLDING = 2
    MOVING = 3


def check_node_id(node_id: int) -> int:
    """Return ``node_id`` if it is a valid node id (1..63), else raise ValueError."""
    if not isinstance(node_id, int) or not MIN_NODE_ID <= node_id <= MAX_NODE_ID:
        raise ValueError(f"node_id must be an integer in 1..63 (0x01..0x3F), got {node_id!r}")
    return node_id


def _frame(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(
        arbitration_id=arbitration_id, data=data.ljust(8, b"\0"), is_extended_id=False
    )


@dataclass(frozen=True)
class Request:
    """A host request: opcode, sequence number (0..255) and up to 6 payload bytes."""

    node_id: int
    op: int
    seq: int
    payload: bytes = b""

    def to_message(self) -> can.Message:
        """Encode as a CAN frame."""
        if len(self.payload) > 6:
            raise ValueError("a request payload holds at most 6 bytes")
        return _frame(REQUEST_BASE + self.node_id, bytes((self.op, self.seq)) + self.payload)

    @classmethod
    def from_message(cls, msg: can.Message) -> Request:
        """Decode a request frame."""
        d = bytes(msg.data)
        return cls(msg.arbitration_id - REQUEST_BASE, d[0], d[1], d[2:8])


@dataclass(frozen=True)
class Response:
    """A device response: echoed opcode and sequence, status, up to 5 payload bytes."""

    node_id: int
    op: int
    seq: int
    status: int
    payload: bytes = b""

    def to_message(self) -> can.Message:
        """Encode as a CAN frame."""
        if len(self.payload) > 5:
            raise ValueError("a response payload holds at most 5 bytes")
        head = bytes((self.op, self.seq, self.status))
        return _frame(RESPONSE_BASE + self.node_id, head + self.payload)

    @classmethod
    def from_message(cls, msg: can.Message) -> Response:
        """Decode a response frame (short frames are zero-padded)."""
        d = bytes(msg.data).ljust(8, b"\0")
        return cls(msg.arbitration_id - RESPONSE_BASE, d[0], d[1], d[2], d[3:8])


@dataclass(frozen=True)
class Heartbeat:
    """A device heartbeat: state, fault flags, wrapping counter."""

    node_id: int
    state: int
    faults: int
    counter: int

    def to_message(self) -> can.Message:
        """Encode as a CAN frame."""
        return _frame(
            HEARTBEAT_BASE + self.node_id, bytes((self.state, self.faults, self.counter & 0xFF))
        )

    @classmethod
    def from_message(cls, msg: can.Message) -> Heartbeat:
        """Decode a heartbeat frame."""
        d = bytes(msg.data).ljust(3, b"\0")
        return cls(msg.arbitration_id - HEARTBEAT_BASE, d[0], d[1], d[2])


def host_heartbeat(node_id: int, counter: int) -> can.Message:
    """The host's heartbeat to one device (the device's guard against a dead host)."""
    return _frame(HOST_HEARTBEAT_BASE + node_id, bytes((counter & 0xFF,)))


# -- payload codecs: little-endian, fixed point; 0.01 deg C per count ----------------------


def encode_celsius(temperature_c: float) -> bytes:
    """Encode a temperature as int16 centi-degrees (range -327.68..327.67 C)."""
    counts = round(temperature_c * 100)
    if not -32768 <= counts <= 32767:
        raise ValueError(f"{temperature_c} C does not fit the protocol's int16 centi-degrees")
    return struct.pack("<h", counts)


def decode_celsius(data: bytes) -> float:
    """Decode int16 centi-degrees."""
    return struct.unpack("<h", data[:2])[0] / 100.0


def encode_ms(seconds: float) -> bytes:
    """Encode a duration as uint16 milliseconds (1..65535)."""
    ms = round(seconds * 1000)
    if not 0 <= ms <= 0xFFFF:
        raise ValueError(f"{seconds} s does not fit the protocol's uint16 milliseconds")
    return struct.pack("<H", ms)


def decode_ms(data: bytes) -> float:
    """Decode uint16 milliseconds to seconds."""
    return struct.unpack("<H", data[:2])[0] / 1000.0
