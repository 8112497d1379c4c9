"""Helpers for the CANopen driver tests: timing, a frame recorder, a fault recorder."""

from __future__ import annotations

import threading
import time

import can

#: Heartbeat consumer time used in these tests, s: short to keep the suite fast, long enough
#: that a loaded machine's thread jitter does not look like a lost device.
CONSUMER_S = 0.3


class BusMonitor:
    """Records every frame on a virtual channel with its receive time (``time.time()``)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []
        self._lock = threading.Lock()
        self._notifier = can.Notifier(self.bus, [self._on_message], timeout=0.01)

    def _on_message(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append(msg)

    def ids_since(self, wall_time: float, ids: set[int]) -> list[can.Message]:
        """Frames with an identifier in ``ids`` sent after ``wall_time``."""
        with self._lock:
            return [m for m in self.frames if m.timestamp > wall_time and m.arbitration_id in ids]

    def close(self) -> None:
        self._notifier.stop()
        self.bus.shutdown()


def wait_for(predicate, timeout_s: float, poll_s: float = 0.002) -> float:
    """Wait until ``predicate()`` is true; return the time waited, s; fail on timeout."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"condition not met within {timeout_s} s")
        time.sleep(poll_s)
    return time.monotonic() - start


class FaultRecorder:
    """A fault listener that notes when (monotonic and wall clock) and what was reported."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.errors: list[Exception] = []
        self.t_monotonic: float | None = None
        self.t_wall: float | None = None

    def __call__(self, device, error) -> None:
        if self.t_monotonic is None:
            self.t_monotonic, self.t_wall = time.monotonic(), time.time()
        self.errors.append(error)
        self.event.set()


def host_ids(node_id: int) -> set[int]:
    """Every identifier the host may send to ``node_id``: NMT, SDO request, RPDO1."""
    return {0x000, 0x600 + node_id, 0x200 + node_id}
