"""Compiled sphere-to-sphere gaps for the keep-out of arms placed before a grasping robot.

The arms are many overlapping spheres (every configuration of a drape stage); a query sphere
only needs the ones within reach, which a uniform grid of cells finds: each query looks at the
cells its reach overlaps and computes the exact gap to every sphere in them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


def build_cells(centres: np.ndarray, cell_m: float):
    """Bucket sphere centres (n, 3) into cubic cells: ``(origin, dims, start, items)``.

    ``items[start[c]:start[c + 1]]`` are the spheres whose centre lies in cell ``c`` (cells in
    x-major order over ``dims``).
    """
    lo = centres.min(axis=0) - 1e-9
    dims = np.floor((centres.max(axis=0) - lo) / cell_m).astype(np.int64) + 1
    ijk = np.floor((centres - lo) / cell_m).astype(np.int64)
    flat = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    items = np.argsort(flat, kind="stable").astype(np.int64)
    counts = np.bincount(flat, minlength=int(dims.prod()))
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return lo, dims, start, items


@njit(cache=True)
def sphere_gaps(pts, r_pts, centres, radii, origin, cell_m, dims, start, items, reach, stop, out):
    """Per query sphere, the smallest gap (m) to the spheres whose centre is within ``reach``.

    Only centres within ``reach`` of the query sphere's surface are looked at: with ``reach``
    the largest radius plus a clearance, ``out[i]`` is at least the clearance (possibly inf)
    where the gap is. A query stops at the first sphere nearer than ``stop``: below it,
    ``out[i]`` is only an upper bound of the gap (``stop = -inf`` gives the exact gap).
    """
    for i in range(pts.shape[0]):
        best = math.inf
        span = r_pts[i] + reach
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        empty = False
        limit = stop + r_pts[i]
        for a in range(3):
            lo[a] = max(int(math.floor((pts[i, a] - span - origin[a]) / cell_m)), 0)
            hi[a] = min(int(math.floor((pts[i, a] + span - origin[a]) / cell_m)), dims[a] - 1)
            if lo[a] > hi[a]:
                empty = True
        if not empty:
            for cx in range(lo[0], hi[0] + 1):
                for cy in range(lo[1], hi[1] + 1):
                    base = (cx * dims[1] + cy) * dims[2]
                    for cz in range(lo[2], hi[2] + 1):
                        c = base + cz
                        for k in range(start[c], start[c + 1]):
                            j = items[k]
                            dx = pts[i, 0] - centres[j, 0]
                            dy = pts[i, 1] - centres[j, 1]
                            dz = pts[i, 2] - centres[j, 2]
                            d = math.sqrt(dx * dx + dy * dy + dz * dz) - radii[j]
                            if d < best:
                                best = d
                        if best < limit:
                            break
                    if best < limit:
                        break
                if best < limit:
                    break
        out[i] = best - r_pts[i]
