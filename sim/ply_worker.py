"""The ply's settling in a child process, so that the physics steps on while the ply solves.

A new set of tacked nodes costs the solver a mask set-up and a few Newton steps (about 10-20
ms on a 600-node ply): in the world's loop that is 10-20 physics steps' worth of time at
once. Here the world hands the boundary conditions over and steps on; the positions are
collected when somebody next reads them (the camera's snapshot, a grasp), by which time the
solve has usually finished. The child runs the same ``sim.ply.PlySettler`` on the same
sequence of requests, so the positions are those an in-process ply would have.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from typing import Any

import numpy as np

from sim._child import batch_priority, connection, spawn, stop

#: Solves allowed in flight before a submit waits for the oldest (bounds the backlog when
#: solves take longer than the ply's update period).
MAX_IN_FLIGHT = 2


def _serve(conn: Any) -> None:
    from sim.ply import PlySettler

    settler = None
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                break
            if msg[0] == "init":
                settler = PlySettler(*msg[1])
                continue
            _, fixed, targets = msg
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                out = ("ok", settler.settle(fixed, targets))
            except Exception as exc:  # reported to the parent, which raises it
                out = ("error", f"{type(exc).__name__}: {exc}")
            conn.send((*out, time.perf_counter() - t0, time.process_time() - c0))
    except (EOFError, BrokenPipeError, ConnectionResetError, KeyboardInterrupt):
        pass  # the parent has gone: nobody to answer


class PlyWorkerError(RuntimeError):
    """The ply worker failed a solve or went away."""


class PlyWorker:
    """The child process settling the ply (same face as the in-process settler).

    Args:
        settler_args: Arguments of ``sim.ply.PlySettler``.
    """

    def __init__(self, settler_args: tuple) -> None:
        self._conn, self._proc = spawn("sim.ply_worker")
        self._in_flight: deque[int] = deque()
        self._latest: np.ndarray | None = None
        self._requests = 0
        #: Wall and processor time the child spent on the solves collected so far, s.
        self.solve_time_s = 0.0
        self.solve_cpu_s = 0.0
        #: Solves collected so far.
        self.solves = 0
        self._send(("init", settler_args))

    @property
    def pending(self) -> bool:
        """Whether a solve's positions have not been read yet."""
        return bool(self._in_flight) or self._latest is not None

    def _send(self, msg: tuple) -> None:
        try:
            self._conn.send(msg)
        except (BrokenPipeError, OSError) as exc:
            raise self._gone() from exc

    def _gone(self) -> PlyWorkerError:
        code = self._proc.poll()
        return PlyWorkerError(f"the ply worker exited (code {code}); the emulated ply is lost")

    def submit(self, fixed: np.ndarray, targets: np.ndarray) -> None:
        """Start a solve (waits for the oldest one when ``MAX_IN_FLIGHT`` are running)."""
        self.poll()
        while len(self._in_flight) >= MAX_IN_FLIGHT:
            self._collect()
        self._send(("solve", fixed, targets))
        self._requests += 1
        self._in_flight.append(self._requests)

    def _collect(self) -> None:
        try:
            status, value, seconds, cpu_seconds = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise self._gone() from exc
        self._in_flight.popleft()
        self.solve_time_s += seconds
        self.solve_cpu_s += cpu_seconds
        self.solves += 1
        if status != "ok":
            raise PlyWorkerError(f"the ply worker failed a solve: {value}")
        self._latest = value

    def poll(self) -> None:
        """Collect finished solves without waiting."""
        while self._in_flight and self._conn.poll():
            self._collect()

    def busy(self) -> bool:
        """Whether a solve is still running (collects finished ones)."""
        self.poll()
        return bool(self._in_flight)

    def result(self) -> np.ndarray:
        """The positions of the latest solve submitted, waiting for it if needed."""
        while self._in_flight:
            self._collect()
        out, self._latest = self._latest, None
        return out

    def close(self) -> None:
        """Stop the child (idempotent)."""
        stop(self._conn, self._proc)


if __name__ == "__main__":
    batch_priority()
    _serve(connection(sys.argv[1]))
