"""A voxel signed-distance field of a mold, for clearance and collision queries (Sec. 6.3).

Built once per mold, with ``scipy.ndimage.distance_transform_edt`` of the voxel grid or, for
a large mold, from its height field (:meth:`DistanceField.from_height_field`), and queried
by trilinear interpolation. Near the surface, where clearances and contacts are
decided, the values are the solid's exact distances (``Mold.distance_field`` supplies them).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage


@dataclass(frozen=True)
class DistanceField:
    """Signed distance to a solid, sampled at voxel centres (positive outside, m).

    Attributes:
        origin: Mold coordinates (3,) of the centre of voxel ``[0, 0, 0]``, m.
        resolution: Voxel edge, m.
        sdf: Signed distances of shape ``(nx, ny, nz)``, float32, m.
        grad: Gradient of ``sdf`` of shape ``(3, nx, ny, nz)``, float32 (unit-less), or None
            to compute it on first use (:meth:`gradient`).
        floor_z: Height of a solid half-space below (the table a mold stands on), m, or
            ``-inf`` for none: the distance is never more than the height above it, also
            outside the grid, where arm links far from the mold still meet the table.
    """

    origin: np.ndarray
    resolution: float
    sdf: np.ndarray
    grad: np.ndarray | None
    floor_z: float = -np.inf

    @classmethod
    def from_occupancy(
        cls,
        occupied: np.ndarray,
        origin: np.ndarray,
        resolution: float,
        exact: Callable[[np.ndarray], np.ndarray] | None = None,
        band: float = 3.0,
        floor_z: float = -np.inf,
    ) -> DistanceField:
        """Build the field from a boolean grid ``(nx, ny, nz)`` of voxels inside the solid.

        The distance transform measures centre-to-centre distances; the solid's surface lies
        about half a voxel from the first occupied centre, so half a voxel is taken off each
        side to put the zero level on the surface (exact for a face between voxel layers,
        within half a voxel otherwise).

        Args:
            occupied: Voxels whose centre is inside the solid.
            origin: Mold coordinates of voxel ``[0, 0, 0]``'s centre, m.
            resolution: Voxel edge, m.
            exact: Optionally, the solid's exact signed distance at points ``(n, 3)``; it
                replaces the transform at the centres within ``band`` voxels of the surface,
                where clearances and contacts are decided (the transform alone is off by up
                to half a voxel there).
            band: See ``exact``.
            floor_z: See the class.
        """
        occupied = np.asarray(occupied, dtype=bool)
        if not occupied.any():
            raise ValueError("occupancy grid is empty")
        outside = ndimage.distance_transform_edt(~occupied, sampling=resolution)
        inside = ndimage.distance_transform_edt(occupied, sampling=resolution)
        half = 0.5 * resolution
        sdf = np.where(occupied, -(inside - half), outside - half)
        if exact is not None:
            idx = np.nonzero(np.abs(sdf) < band * resolution)
            centres = np.asarray(origin, dtype=float) + resolution * np.stack(idx, axis=1)
            sdf[idx] = exact(centres)
        sdf = sdf.astype(np.float32)
        grad = np.stack(np.gradient(sdf, resolution), axis=0).astype(np.float32)
        return cls(np.asarray(origin, dtype=float), float(resolution), sdf, grad, float(floor_z))

    @classmethod
    def from_height_field(
        cls,
        top: np.ndarray,
        origin: np.ndarray,
        resolution: float,
        n_z: int,
        exact: Callable[[np.ndarray], np.ndarray] | None = None,
        band: float = 3.0,
        floor_z: float = -np.inf,
    ) -> DistanceField:
        """Build the field of a height-field solid without a 3-D distance transform.

        The solid fills ``z <= top[i, j]`` over each grid column (``top (nx, ny)``, m; a
        table is a column of height 0). Each column is taken as a vertical half-line below
        its top, so the squared distance from a voxel at height ``z`` is the least over
        columns of the squared horizontal distance plus ``max(0, z - top) ** 2`` (outside;
        ``max(0, top - z) ** 2`` to the space above, inside): per z layer a 2-D transform of
        a sampled function (lower envelopes of parabolas, two passes), linear in the voxels
        and without the transform's index arrays. Within ``band`` voxels of the surface the
        values are replaced by ``exact`` as in :meth:`from_occupancy`. The gradient is
        computed on first use.

        Args:
            top: Column tops, m.
            origin: Mold coordinates of voxel ``[0, 0, 0]``'s centre, m.
            resolution: Voxel edge, m.
            n_z: Voxels along z.
            exact: The solid's exact signed distance at points ``(n, 3)`` (positive outside).
            band: See ``exact``.
            floor_z: See the class.
        """
        top = np.ascontiguousarray(top, dtype=float)
        origin = np.asarray(origin, dtype=float)
        sdf = _column_sdf(top, float(origin[2]), float(resolution), int(n_z))
        if exact is not None:
            idx = np.nonzero(np.abs(sdf) < band * resolution)
            centres = origin + resolution * np.stack(idx, axis=1)
            sdf[idx] = exact(centres)
        return cls(origin, float(resolution), sdf, None, float(floor_z))

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape ``(nx, ny, nz)``."""
        return self.sdf.shape  # type: ignore[return-value]

    def _index(self, p_mold: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return fractional voxel indices (3, n), clamped to the grid, and the clamp offset."""
        p = np.asarray(p_mold, dtype=float).reshape(-1, 3)
        idx = (p - self.origin) / self.resolution
        hi = np.array(self.sdf.shape, dtype=float) - 1.0
        clamped = np.clip(idx, 0.0, hi)
        # Outside the grid the field is continued by the distance to the grid's boundary, so
        # it keeps growing away from the mold.
        extra = np.linalg.norm((idx - clamped) * self.resolution, axis=1)
        return clamped.T, extra

    def distance(self, p_mold: np.ndarray) -> np.ndarray:
        """Return signed distances (n,) of points ``(n, 3)`` in the mold frame, m.

        Trilinear in the voxel centres' values, continued outside the grid by the distance
        to its boundary (a compiled loop; :meth:`distance_reference` is the same through
        ``scipy.ndimage.map_coordinates``, about ten times slower on the few dozen points a
        robot's spheres query at once).
        """
        p = np.ascontiguousarray(np.asarray(p_mold, dtype=float).reshape(-1, 3))
        return _trilinear(self.sdf, self.origin, self.resolution, p, self.floor_z)

    def distance_reference(self, p_mold: np.ndarray) -> np.ndarray:
        """:meth:`distance` through ``scipy.ndimage.map_coordinates`` (the tests' reference)."""
        idx, extra = self._index(p_mold)
        d = ndimage.map_coordinates(self.sdf, idx, order=1, mode="nearest")
        z = np.asarray(p_mold, dtype=float).reshape(-1, 3)[:, 2]
        return np.minimum(d + extra, z - self.floor_z)

    def gradient(self, p_mold: np.ndarray) -> np.ndarray:
        """Return the field's gradient (n, 3) at points ``(n, 3)``."""
        idx, extra = self._index(p_mold)
        grad = self.grad
        if grad is None:
            grad = self.__dict__.get("_grad")
            if grad is None:
                grad = np.stack(np.gradient(self.sdf, self.resolution), axis=0).astype(np.float32)
                object.__setattr__(self, "_grad", grad)  # derived data, not state
        g = np.stack(
            [ndimage.map_coordinates(g, idx, order=1, mode="nearest") for g in grad],
            axis=1,
        )
        p = np.asarray(p_mold, dtype=float).reshape(-1, 3)
        d = ndimage.map_coordinates(self.sdf, idx, order=1, mode="nearest") + extra
        floor = p[:, 2] - self.floor_z < d
        g[floor] = (0.0, 0.0, 1.0)
        return g


@njit(cache=True)
def _trilinear(sdf, origin, resolution, P, floor_z):
    """Trilinear interpolation of ``sdf`` at mold points ``P`` (n, 3), clamped to the grid.

    Plus the distance from each point to the grid where it lies outside, and never more than
    the height above ``floor_z`` (``-inf``: no floor). The interpolated value is rounded to
    float32 as ``map_coordinates`` does on a float32 grid.
    """
    nx, ny, nz = sdf.shape
    out = np.empty(P.shape[0])
    hi = (nx - 1.0, ny - 1.0, nz - 1.0)
    for k in range(P.shape[0]):
        extra2 = 0.0
        f = np.empty(3)
        i0 = np.empty(3, dtype=np.int64)
        for a in range(3):
            x = (P[k, a] - origin[a]) / resolution
            c = min(max(x, 0.0), hi[a])
            extra2 += ((x - c) * resolution) ** 2
            n = sdf.shape[a]
            i = int(math.floor(c))
            if i > n - 2:
                i = n - 2
            if i < 0:
                i = 0
            i0[a] = i
            f[a] = c - i if n > 1 else 0.0
        i, j, l = i0[0], i0[1], i0[2]
        i1 = min(i + 1, nx - 1)
        j1 = min(j + 1, ny - 1)
        l1 = min(l + 1, nz - 1)
        fx, fy, fz = f[0], f[1], f[2]
        c00 = sdf[i, j, l] * (1.0 - fx) + sdf[i1, j, l] * fx
        c10 = sdf[i, j1, l] * (1.0 - fx) + sdf[i1, j1, l] * fx
        c01 = sdf[i, j, l1] * (1.0 - fx) + sdf[i1, j, l1] * fx
        c11 = sdf[i, j1, l1] * (1.0 - fx) + sdf[i1, j1, l1] * fx
        c0 = c00 * (1.0 - fy) + c10 * fy
        c1 = c01 * (1.0 - fy) + c11 * fy
        d = np.float32(c0 * (1.0 - fz) + c1 * fz)
        out[k] = min(np.float64(d) + math.sqrt(extra2), P[k, 2] - floor_z)
    return out


@njit(cache=True)
def _envelope(f, h, d, v, zc):
    """1-D squared distance transform: ``d[p] = min_q (h (p - q)) ** 2 + f[q]`` (in place).

    The lower envelope of the parabolas rooted at the samples (Felzenszwalb and
    Huttenlocher); ``v`` (int) and ``zc`` (float, one longer) are scratch arrays.
    """
    n = f.shape[0]
    h2 = h * h
    k = 0
    v[0] = 0
    zc[0] = -np.inf
    zc[1] = np.inf
    for q in range(1, n):
        while True:
            r = v[k]
            s = ((f[q] + h2 * q * q) - (f[r] + h2 * r * r)) / (2.0 * h2 * (q - r))
            if s <= zc[k] and k > 0:
                k -= 1
            else:
                break
        k += 1
        v[k] = q
        zc[k] = s
        zc[k + 1] = np.inf
    k = 0
    for p in range(n):
        while zc[k + 1] < p:
            k += 1
        r = v[k]
        d[p] = h2 * (p - r) * (p - r) + f[r]


@njit(cache=True)
def _layer(g, h, out):
    """2-D squared distance transform of the sampled function ``g (nx, ny)`` into ``out``."""
    nx, ny = g.shape
    m = max(nx, ny)
    v = np.empty(m, dtype=np.int64)
    zc = np.empty(m + 1)
    f = np.empty(m)
    d = np.empty(m)
    tmp = np.empty((nx, ny))
    for j in range(ny):
        for i in range(nx):
            f[i] = g[i, j]
        _envelope(f[:nx], h, d[:nx], v, zc)
        for i in range(nx):
            tmp[i, j] = d[i]
    for i in range(nx):
        for j in range(ny):
            f[j] = tmp[i, j]
        _envelope(f[:ny], h, d[:ny], v, zc)
        for j in range(ny):
            out[i, j] = d[j]


@njit(cache=True)
def _column_sdf(top, z0, h, n_z):
    """Signed distance (nx, ny, n_z) float32 to the columns ``z <= top`` (see the caller)."""
    nx, ny = top.shape
    sdf = np.empty((nx, ny, n_z), dtype=np.float32)
    g = np.empty((nx, ny))
    d_out = np.empty((nx, ny))
    d_in = np.empty((nx, ny))
    for k in range(n_z):
        z = z0 + h * k
        any_in = False
        any_out = False
        for i in range(nx):
            for j in range(ny):
                e = z - top[i, j]
                if e > 0.0:
                    any_out = True
                else:
                    any_in = True
        # Outside: to the solid below the tops.
        if any_out:
            for i in range(nx):
                for j in range(ny):
                    e = z - top[i, j]
                    g[i, j] = e * e if e > 0.0 else 0.0
            _layer(g, h, d_out)
        # Inside: to the space above the tops.
        if any_in:
            for i in range(nx):
                for j in range(ny):
                    e = top[i, j] - z
                    g[i, j] = e * e if e > 0.0 else 0.0
            _layer(g, h, d_in)
        for i in range(nx):
            for j in range(ny):
                if z > top[i, j]:
                    sdf[i, j, k] = math.sqrt(d_out[i, j])
                else:
                    sdf[i, j, k] = -math.sqrt(d_in[i, j])
    return sdf
