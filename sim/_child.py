"""Worker processes of the emulator: a fresh interpreter on an inherited pipe.

The render worker (``sim.render_worker``) and the ply worker (``sim.ply_worker``) both run
this way. Unlike multiprocessing's spawn a child does not re-run the parent's main script,
and unlike fork it shares no PyBullet state.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from multiprocessing.connection import Connection, Pipe


def spawn(module: str, *args: str, env: dict[str, str] | None = None) -> tuple[
    Connection, subprocess.Popen
]:
    """Start ``python -m module <pipe fd> *args``; return the parent's end and the process.

    ``env`` adds to (or overrides) the parent's environment.
    """
    conn, child = Pipe()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", module, str(child.fileno()), *args],
            pass_fds=[child.fileno()],
            env={**os.environ, **(env or {})},
        )
    except BaseException:
        conn.close()
        raise
    finally:
        child.close()
    return conn, proc


def stop(conn: Connection, proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """Ask the child to stop, wait for it (killing it after ``timeout_s``), close the pipe.

    Replies nobody collected may fill the pipe and block the child in ``send``: they are
    read off until it has gone. Idempotent.
    """
    if proc.poll() is None:
        try:
            conn.send(("stop",))
            deadline = time.monotonic() + timeout_s
            while proc.poll() is None and time.monotonic() < deadline:
                if conn.poll(0.01):
                    conn.recv()
        except (BrokenPipeError, EOFError, OSError):
            pass
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    conn.close()


def batch_priority() -> None:
    """Run as a batch task: the same share of the processor, but no preemption.

    Waking up (a request) does not preempt the physics loop that sent it. As a normal task
    the render worker took the parent's processor on every request whenever the machine had
    no idle one, and the parent's send of a few kilobytes then waited the 4 ms a frame
    renders for.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):  # not Linux
        pass


def connection(fd: str) -> Connection:
    """The child's end of the pipe from its command-line argument."""
    return Connection(int(fd))
