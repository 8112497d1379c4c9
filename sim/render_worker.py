"""A depth renderer in a child process, so that frames render while the physics steps on.

Holds a ``SceneRenderer`` in the child and forwards scene set-up and frame requests over a
pipe; results come back in request order. The child also applies the sensor noise the world
asks for (seeded per frame, so the picture is the same as rendered in the loop); no clock:
the world decides what to render and when. Depth images travel through memory-mapped frame
slots (files in ``/dev/shm``), not the pipe: a 424x240 frame is 400 kB, and pushed through a
64 kB pipe it cost the parent 6 ms of waiting per frame and kept the child blocked in
``write`` until the parent read it.
"""

from __future__ import annotations

import ast
import itertools
import mmap
import os
import sys
import tempfile
import time
import weakref
from collections import deque
from typing import Any

import numpy as np

from sim._child import batch_priority, connection, spawn, stop
from sim.camera import DepthNoise, Pinhole, apply_noise
from sim.urdf import SCRATCH_ENV, scratch_dir


def _serve(
    conn: Any, near_m: float, far_m: float, arm_triangles: int | None, layers: bool
) -> None:
    from sim.render import SceneRenderer

    renderer = SceneRenderer(near_m, far_m, arm_triangles, layers)
    last_faces = None
    slots: dict[str, mmap.mmap] = {}
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                break
            if msg[0] == "call":
                getattr(renderer, msg[1])(*msg[2])
                continue
            _, key, k, T, arm_q, ply, noise, seed, slot = msg
            t0, c0 = time.perf_counter(), time.process_time()
            for name, q in arm_q.items():
                renderer.sync_arm(name, q)
            if ply is not None:
                verts, faces = ply
                faces = last_faces = faces if faces is not None else last_faces
                renderer.sync_ply(verts, faces)
            depth = renderer.depth(k, T)
            if noise is not None:
                depth = apply_noise(depth, noise, np.random.default_rng(seed))
            depth = depth.astype(np.float32)
            mm = slots.get(slot)
            if mm is None:
                mm = slots[slot] = _map(slot, depth.nbytes)
            np.frombuffer(mm, np.float32, depth.size)[:] = depth.ravel()
            conn.send((key, time.perf_counter() - t0, time.process_time() - c0))
    except (EOFError, BrokenPipeError, ConnectionResetError, KeyboardInterrupt):
        pass  # the parent has gone: nobody to answer
    finally:
        for mm in slots.values():
            mm.close()
        renderer.close()


def _map(path: str, nbytes: int) -> mmap.mmap:
    """Map a frame slot file of at least ``nbytes`` (read and write)."""
    fd = os.open(path, os.O_RDWR)
    try:
        return mmap.mmap(fd, nbytes)
    finally:
        os.close(fd)


def _slot_dir() -> str:
    """Where frame slots live: shared memory if the system has it, else the temp folder."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else (
        tempfile.gettempdir()
    )


class _Slot:
    """One memory-mapped depth image the child renders into and the parent copies out."""

    _ids = itertools.count()

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        nbytes = 4 * shape[0] * shape[1]
        fd, self.path = tempfile.mkstemp(prefix=f"layup-frame-{os.getpid()}-{next(self._ids)}-",
                                         dir=_slot_dir())  # fmt: skip
        try:
            os.ftruncate(fd, nbytes)
            self.mm = mmap.mmap(fd, nbytes)
        finally:
            os.close(fd)
        # The file goes with the slot, even when nobody closes the worker.
        self._unlink = weakref.finalize(self, _unlink, self.path)

    def read(self) -> np.ndarray:
        """A copy of the image in the slot."""
        n = self.shape[0] * self.shape[1]
        return np.frombuffer(self.mm, np.float32, n).reshape(self.shape).copy()

    def close(self) -> None:
        self.mm.close()
        self._unlink()


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


class RenderWorker:
    """The child process, its pipe and the frame slots.

    Args:
        near_m, far_m, arm_triangles, layers: As for :class:`sim.render.SceneRenderer`.
    """

    def __init__(
        self,
        near_m: float = 0.1,
        far_m: float = 4.0,
        arm_triangles: int | None = 600,
        layers: bool = True,
    ) -> None:
        self._conn, self._proc = spawn(
            "sim.render_worker", repr(near_m), repr(far_m), repr(arm_triangles),
            repr(bool(layers)), env={SCRATCH_ENV: str(scratch_dir())},
        )  # fmt: skip
        self._pending: deque[tuple[Any, _Slot]] = deque()
        self._done: dict[Any, np.ndarray] = {}
        self._slots: list[_Slot] = []
        self._free: dict[tuple[int, int], list[_Slot]] = {}
        #: Time the child spent on the frames collected so far (render and noise), s.
        self.render_time_s = 0.0
        #: The child's processor time on those frames, s (less than the wall time when
        #: other processes share its core).
        self.render_cpu_s = 0.0
        #: Frames collected so far.
        self.frames = 0

    def call(self, method: str, *args: Any) -> None:
        """Run ``SceneRenderer.method(*args)`` in the child (scene set-up; no reply)."""
        self._conn.send(("call", method, args))

    def request(
        self,
        key: Any,
        k: Pinhole,
        T_world_camera: np.ndarray,
        arm_q: dict[str, np.ndarray],
        ply: tuple[np.ndarray, np.ndarray] | None,
        noise: DepthNoise | None = None,
        seed: Any = None,
    ) -> None:
        """Ask for the depth of the scene in the given state; collect it with ``result``.

        With ``noise`` the frame comes back measured (``sim.camera.apply_noise`` with a
        generator seeded by ``seed``), else it is the true depth.
        """
        shape = (int(k.height), int(k.width))
        free = self._free.setdefault(shape, [])
        if free:
            slot = free.pop()
        else:
            slot = _Slot(shape)
            self._slots.append(slot)
        self._conn.send(("frame", key, k, np.asarray(T_world_camera), arm_q, ply, noise, seed,
                         slot.path))  # fmt: skip
        self._pending.append((key, slot))

    def _collect(self) -> Any:
        key, seconds, cpu_seconds = self._conn.recv()
        _, slot = self._pending.popleft()
        self._done[key] = slot.read()
        self._free[slot.shape].append(slot)
        self.render_time_s += seconds
        self.render_cpu_s += cpu_seconds
        self.frames += 1
        return key

    def poll(self) -> None:
        """Collect every finished frame without waiting."""
        while self._pending and self._conn.poll():
            self._collect()

    def result(self, key: Any) -> np.ndarray:
        """The depth of frame ``key``, waiting for it if needed (kept until discarded)."""
        while key not in self._done:
            if all(key != k for k, _ in self._pending):
                raise KeyError(f"frame {key!r} was never requested")
            self._collect()
        return self._done[key].copy()  # a frame may be read more than once

    def discard(self, keep: set[Any]) -> None:
        """Forget finished frames not in ``keep``."""
        for key in [k for k in self._done if k not in keep]:
            del self._done[key]

    def close(self) -> None:
        """Stop the child (idempotent)."""
        stop(self._conn, self._proc)
        for slot in self._slots:
            slot.close()
        self._slots.clear()
        self._free.clear()


class WorkerScene:
    """The in-process face of a worker: the scene set-up calls of ``SceneRenderer``."""

    def __init__(self, worker: RenderWorker) -> None:
        self.worker = worker

    def add_static_box(self, *args: Any) -> None:
        """See :meth:`sim.render.SceneRenderer.add_static_box`."""
        self.worker.call("add_static_box", *args)

    def add_static_mesh(self, *args: Any) -> None:
        """See :meth:`sim.render.SceneRenderer.add_static_mesh`."""
        self.worker.call("add_static_mesh", *args)

    def move_static(self, *args: Any) -> None:
        """See :meth:`sim.render.SceneRenderer.move_static`."""
        self.worker.call("move_static", *args)

    def add_arm(self, *args: Any) -> None:
        """See :meth:`sim.render.SceneRenderer.add_arm`."""
        self.worker.call("add_arm", *args)

    def close(self) -> None:
        """Stop the worker."""
        self.worker.close()


if __name__ == "__main__":
    batch_priority()
    _serve(connection(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]),
           ast.literal_eval(sys.argv[4]), ast.literal_eval(sys.argv[5]))  # fmt: skip
