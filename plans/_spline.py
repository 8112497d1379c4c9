"""Compiled evaluation of fitted tensor-product B-splines, for large gridded height fields.

The same arithmetic as FITPACK's ``bispeu`` (de Boor's recurrence of ``fpbspl``, the sum of
``fpbisp`` in its order), so values are bit for bit those of ``RectBivariateSpline``, but the
knot interval is found by bisection: FITPACK walks the knots from the first on every call,
which made each query cost time in proportion to the grid's side.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def tensor_spline(tx, ty, c, kx, ky, x, y):
    """Values (n,) at points ``x, y (n,)`` of a tensor-product spline.

    Its knots are ``tx, ty``, its coefficients ``c`` (flat, ``len(tx) - kx - 1`` by
    ``len(ty) - ky - 1``) and its degrees ``kx, ky``. Points outside the knots' span are
    clamped to it, as FITPACK does.
    """
    out = np.empty(x.shape[0])
    nx, ny = tx.shape[0], ty.shape[0]
    nky1 = ny - ky - 1
    hx = np.empty(kx + 1)
    hy = np.empty(ky + 1)
    hh = np.empty(max(kx, ky) + 1)
    for p in range(x.shape[0]):
        ax = min(max(x[p], tx[kx]), tx[nx - kx - 1])
        lx = _interval(tx, kx, ax)
        _fpbspl(tx, kx, ax, lx, hx, hh)
        ay = min(max(y[p], ty[ky]), ty[ny - ky - 1])
        ly = _interval(ty, ky, ay)
        _fpbspl(ty, ky, ay, ly, hy, hh)
        sp = 0.0
        for i1 in range(kx + 1):
            base = (lx - kx + i1) * nky1 + ly - ky
            for j1 in range(ky + 1):
                sp = sp + c[base + j1] * hx[i1] * hy[j1]
        out[p] = sp
    return out


@njit(cache=True)
def _interval(t, k, a):
    """The largest ``l`` in ``[k, len(t) - k - 2]`` with ``t[l] <= a``."""
    lo, hi = k, t.shape[0] - k - 2
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if t[mid] <= a:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True)
def _fpbspl(t, k, x, l, h, hh):
    """The ``k + 1`` non-zero B-splines of degree ``k`` at ``x`` in interval ``l``, into ``h``."""
    h[0] = 1.0
    for j in range(1, k + 1):
        for i in range(j):
            hh[i] = h[i]
        h[0] = 0.0
        for i in range(1, j + 1):
            tli = t[l + i]
            tlj = t[l + i - j]
            if tli == tlj:
                h[i] = 0.0
                continue
            f = hh[i - 1] / (tli - tlj)
            h[i - 1] = h[i - 1] + f * (tli - x)
            h[i] = f * (x - tlj)
