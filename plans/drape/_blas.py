"""Scoped single-threaded OpenBLAS for the drape solver's small banded factorisations.

It lowers OpenBLAS's thread count only while a solve runs and restores it afterwards; where
no OpenBLAS is found (other BLAS builds, non-Linux systems) it does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import threading
from collections.abc import Iterator

_LOCK = threading.Lock()
_HANDLES: list[tuple[ctypes._CFuncPtr, ctypes._CFuncPtr]] | None = None
_DEPTH = 0
_SAVED: list[int] = []


def _find() -> list[tuple[ctypes._CFuncPtr, ctypes._CFuncPtr]]:
    # Loaded after numpy and scipy.linalg import: both ship their own OpenBLAS copy.
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401

    found = []
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({line.split()[-1] for line in fh if "openblas" in line.lower()})
    except OSError:
        return found
    names = (
        ("openblas_get_num_threads", "openblas_set_num_threads"),
        ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
        ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
        ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    )
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get_name, set_name in names:
            get_fn = getattr(lib, get_name, None)
            set_fn = getattr(lib, set_name, None)
            if get_fn is not None and set_fn is not None:
                get_fn.restype = ctypes.c_int
                set_fn.argtypes = [ctypes.c_int]
                found.append((get_fn, set_fn))
                break
    return found


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the body with OpenBLAS limited to one thread; nests; restores the old counts.

    The solver's LAPACK calls are small (a band of ~150 by ~1500); OpenBLAS threads only add
    synchronisation there, and on a busy two-core machine they made a solve several times slower.
    """
    global _HANDLES, _DEPTH, _SAVED
    with _LOCK:
        if _HANDLES is None:
            _HANDLES = _find()
        if _DEPTH == 0:
            _SAVED = [get() for get, _ in _HANDLES]
            for _, set_ in _HANDLES:
                set_(1)
        _DEPTH += 1
    try:
        yield
    finally:
        with _LOCK:
            _DEPTH -= 1
            if _DEPTH == 0:
                for (_, set_), n in zip(_HANDLES, _SAVED, strict=True):
                    set_(n)
