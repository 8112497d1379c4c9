"""Capability map of the arm's flange (paper Sec. 7.3): per voxel, reachable orientations.

Built from batched random joint samples, filled where sampling is thin and checked at the
workspace boundary by IK; stored as one compact file. It approximates reachability for fast
placement search; it never replaces the exact, constrained IK check.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from plans.errors import LayupError
from plans.robot.model import N_JOINTS, Iiwa14

FORMAT_VERSION = 4
_SALT_SAMPLES = 0x5EED
_SALT_IK = 0x1C
_TABLE_U, _TABLE_PHI = 256, 512
_BOUNDS_TABLE = 4096
Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class VoxelGrid:
    """A regular grid of cubic voxels in the robot base frame.

    Attributes:
        origin: the lower corner of voxel (0, 0, 0) (m), shape (3,).
        voxel_m: voxel edge length (m).
        shape: number of voxels along x, y, z.
    """

    origin: np.ndarray
    voxel_m: float
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        o = np.asarray(self.origin, dtype=float).reshape(3)
        if not self.voxel_m > 0.0 or any(int(s) < 1 for s in self.shape):
            raise LayupError("a voxel grid needs a positive voxel size and shape")
        o.setflags(write=False)
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))

    @classmethod
    def around(cls, center: np.ndarray, half_extent_m: float, voxel_m: float) -> VoxelGrid:
        """Return the grid of cubes covering a cube of ``half_extent_m`` around ``center``."""
        n = int(np.ceil(2.0 * half_extent_m / voxel_m))
        origin = np.asarray(center, dtype=float) - 0.5 * n * voxel_m
        return cls(origin, voxel_m, (n, n, n))

    @property
    def size(self) -> int:
        """Number of voxels."""
        return int(np.prod(self.shape))

    def index(self, p: np.ndarray) -> np.ndarray:
        """Return the flat voxel index of each point (n, 3), or -1 outside the grid."""
        ijk = np.floor((np.asarray(p, dtype=float) - self.origin) / self.voxel_m).astype(np.int64)
        i, j, k = ijk[..., 0], ijk[..., 1], ijk[..., 2]
        nx, ny, nz = self.shape
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny) & (k >= 0) & (k < nz)
        return np.where(inside, (i * ny + j) * nz + k, -1)  # row-major flat index

    def centers(self, flat: np.ndarray) -> np.ndarray:
        """Return the centres (n, 3) of voxels given by flat indices."""
        ijk = np.array(np.unravel_index(np.asarray(flat), self.shape)).T
        return self.origin + (ijk + 0.5) * self.voxel_m


def fibonacci_sphere(n: int) -> np.ndarray:
    """Return ``n`` nearly evenly spread unit vectors (n, 3)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


@dataclass(frozen=True)
class OrientationBins:
    """A discretisation of SO(3): flange z directions times roll about them.

    Attributes:
        n_directions: z-axis direction bins (nearest of a Fibonacci sphere).
        n_roll: roll bins of the flange x axis about the z direction.
    """

    n_directions: int = 64
    n_roll: int = 8

    def __post_init__(self) -> None:
        if self.n_directions < 2 or self.n_roll < 1:
            raise LayupError("orientation bins need >= 2 directions and >= 1 roll bin")

    @property
    def n_cells(self) -> int:
        """Number of orientation cells."""
        return self.n_directions * self.n_roll

    def _frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cached = self.__dict__.get("_cache")
        if cached is None:
            d = fibonacci_sphere(self.n_directions)
            ref = np.where(np.abs(d[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
            e1 = np.cross(ref, d)
            e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
            # Nearest direction by table lookup over (cos theta, phi): a fixed function of
            # the direction, as exact as the build needs since build and query share it.
            u = (np.arange(_TABLE_U) + 0.5) / _TABLE_U * 2.0 - 1.0
            phi = (np.arange(_TABLE_PHI) + 0.5) / _TABLE_PHI * 2.0 * np.pi - np.pi
            uu, pp = np.meshgrid(u, phi, indexing="ij")
            s = np.sqrt(1.0 - uu**2)
            c = np.stack([s * np.cos(pp), s * np.sin(pp), uu], axis=-1).reshape(-1, 3)
            table = np.argmax(c @ d.T, axis=1).astype(np.int32).reshape(_TABLE_U, _TABLE_PHI)
            cached = (d, e1, np.cross(d, e1), table)
            object.__setattr__(self, "_cache", cached)  # derived data, not state
        return cached[:3]

    def direction_bins(self, z: np.ndarray) -> np.ndarray:
        """Return the direction bin of unit vectors (n, 3)."""
        self._frames()
        table = self.__dict__["_cache"][3]
        z = np.asarray(z, dtype=float)
        iu = ((z[:, 2] + 1.0) * (0.5 * _TABLE_U)).astype(np.int64)
        ip = ((np.arctan2(z[:, 1], z[:, 0]) + np.pi) * (_TABLE_PHI / (2.0 * np.pi))).astype(
            np.int64
        )
        return table[np.clip(iu, 0, _TABLE_U - 1), np.clip(ip, 0, _TABLE_PHI - 1)]

    def cells(self, R: np.ndarray) -> np.ndarray:
        """Return the cell index of each rotation (n, 3, 3) (columns: flange axes).

        The roll bin of ``atan2(s, c)`` over ``[-pi, pi)``; with 8 bins it is the octant of
        ``(c, s)``, found by comparisons (:func:`_octant`), which the compiled query uses
        too: its ``atan2`` had been 40 % of a query.
        """
        _, e1, e2 = self._frames()
        k = self.direction_bins(R[:, :, 2])
        x = R[:, :, 0]
        s = np.einsum("ni,ni->n", x, e2[k])
        c = np.einsum("ni,ni->n", x, e1[k])
        if self.n_roll == 8:
            return k * 8 + _octant_np(s, c)
        roll = np.arctan2(s, c)
        r = np.floor((roll + np.pi) / (2.0 * np.pi) * self.n_roll).astype(np.int64)
        return k * self.n_roll + np.clip(r, 0, self.n_roll - 1)


@dataclass(frozen=True)
class ArmBounds:
    """Exact necessary conditions of reach of an arm with a spherical shoulder and wrist.

    The iiwa's joint 1-3 axes meet at the shoulder ``s`` and its joint 5-7 axes at the wrist
    centre ``w``, which lies ``wrist_offset_m`` behind the flange along the flange z axis. So
    for any flange pose, with ``d = |w - s|`` and ``u = (w - s) / d``:

    * joint 4 sets ``d`` alone: ``d_min <= d <= upper + fore`` (the reachable shell);
    * joint 6 is the angle between the forearm and the flange z axis, and the forearm makes
      the angle ``alpha(d)`` with ``u`` whatever the elbow's swivel, so the flange z axis lies
      within ``q6_max + alpha`` of ``u``;
    * joint 2 is the angle between the upper arm and the base z axis, and the upper arm
      makes ``beta(d)`` with ``u``, so ``u`` lies within ``q2_max + beta`` of the base z axis.

    A configuration's own flange pose always passes (tested), so these tests cost the map
    no recall; they remove most of what a voxel summary overpredicts at the workspace's
    inner and outer boundaries, which is where placement searches. Necessary, not
    sufficient: the voxel summaries still decide inside.

    Attributes:
        shoulder: the shoulder point in the base frame (3,) (m).
        upper_m: shoulder to elbow (m).
        fore_m: elbow to wrist centre (m).
        wrist_offset_m: wrist centre to flange along the flange z axis (m).
        q2_max_rad, q4_max_rad, q6_max_rad: the symmetric limits of joints 2, 4 and 6.
        tol: slack of every test (m and rad), for float rounding.
    """

    shoulder: np.ndarray
    upper_m: float
    fore_m: float
    wrist_offset_m: float
    q2_max_rad: float
    q4_max_rad: float
    q6_max_rad: float
    tol: float = 1e-6

    def __post_init__(self) -> None:
        s = np.asarray(self.shoulder, dtype=float).reshape(3)
        s.setflags(write=False)
        object.__setattr__(self, "shoulder", s)
        if min(self.upper_m, self.fore_m, self.wrist_offset_m) <= 0.0:
            raise LayupError("arm bounds need positive link lengths")

    @classmethod
    def of(cls, robot: Iiwa14) -> ArmBounds:
        """Read the bounds off the robot model (zero configuration: the arm straight up)."""
        T = robot.fk_links(np.zeros(N_JOINTS))
        s, e, w = T[2, :3, 3], T[4, :3, 3], T[6, :3, 3]
        f = robot.fk(np.zeros(N_JOINTS))
        up = np.array([0.0, 0.0, 1.0])
        for a, b in ((s, e), (e, w), (w, f[:3, 3])):
            d = b - a
            if np.linalg.norm(np.cross(d, up)) > 1e-9 or d[2] <= 0.0:
                raise LayupError("arm bounds assume the zero configuration points straight up")
        lim = robot.limits
        qm = np.minimum(-lim.q_min, lim.q_max)
        return cls(
            s,
            float(np.linalg.norm(e - s)),
            float(np.linalg.norm(w - e)),
            float(np.linalg.norm(f[:3, 3] - w)),
            float(qm[1]),
            float(qm[3]),
            float(qm[5]),
        )

    def to_json(self) -> dict:
        """Plain numbers, for the map file's metadata."""
        return {
            "shoulder": self.shoulder.tolist(),
            "upper_m": self.upper_m,
            "fore_m": self.fore_m,
            "wrist_offset_m": self.wrist_offset_m,
            "q2_max_rad": self.q2_max_rad,
            "q4_max_rad": self.q4_max_rad,
            "q6_max_rad": self.q6_max_rad,
            "tol": self.tol,
        }

    @classmethod
    def from_json(cls, d: dict) -> ArmBounds:
        """Inverse of :meth:`to_json`."""
        return cls(
            np.asarray(d["shoulder"], dtype=float),
            *(
                float(d[k])
                for k in (
                    "upper_m",
                    "fore_m",
                    "wrist_offset_m",
                    "q2_max_rad",
                    "q4_max_rad",
                    "q6_max_rad",
                    "tol",
                )
            ),
        )

    @property
    def shell_m(self) -> tuple[float, float]:
        """Smallest and largest shoulder-to-wrist distance (m)."""
        a, b = self.upper_m, self.fore_m
        return math.sqrt(a * a + b * b + 2.0 * a * b * math.cos(self.q4_max_rad)), a + b

    def shell_margin(self, p_flange: np.ndarray, z_flange: np.ndarray) -> np.ndarray:
        """How far (m) the wrist centre lies inside the shell, (n,); negative outside.

        Joint 4 sits at a limit where it is 0: a path that starts there cannot move closer
        to the shoulder (or further) on that branch, so placement prefers some margin.
        """
        v = p_flange - self.wrist_offset_m * z_flange - self.shoulder
        d = np.sqrt(np.einsum("ni,ni->n", v, v))
        d_min, d_max = self.shell_m
        return np.minimum(d - d_min, d_max - d)

    def limits(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """cos(q6_max + alpha(d)) and cos(q2_max + beta(d)) (-1 where the sum passes pi).

        The flange z axis must make at least the first cosine with ``u``, and ``u`` at least
        the second with the base z axis; both depend on the shoulder-wrist distance alone.
        """
        a, b = self.upper_m, self.fore_m
        dc = np.clip(d, 1e-9, a + b)
        ca = np.clip((b * b + dc * dc - a * a) / (2.0 * b * dc), -1.0, 1.0)
        cb = np.clip((a * a + dc * dc - b * b) / (2.0 * a * dc), -1.0, 1.0)
        out = []
        for q, cx in ((self.q6_max_rad, ca), (self.q2_max_rad, cb)):
            # cos(q + x) = cos q cos x - sin q sin x while q + x <= pi, else any angle passes.
            cq, sq = math.cos(q), math.sin(q)
            out.append(np.where(cx >= -cq, cq * cx - sq * np.sqrt(1.0 - cx * cx), -1.0))
        return out[0], out[1]

    def _table(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """Both limits tabulated over the shell, each bin's entry the least over the bin."""
        cached = self.__dict__.get("_tab")
        if cached is None:
            d_min, d_max = self.shell_m
            n = _BOUNDS_TABLE
            step = (d_max - d_min) / n
            # The least of a bin's edges, centre and quarter points (the limits are smooth
            # and monotone in d over a bin a few tenths of a millimetre wide), less a slack.
            d = d_min + step * (np.arange(n)[:, None] + np.linspace(0.0, 1.0, 5)[None])
            l6, l2 = self.limits(d.ravel())
            slack = 1e-6 + self.tol
            t6 = l6.reshape(n, 5).min(axis=1) - slack
            t2 = l2.reshape(n, 5).min(axis=1) - slack
            cached = (t6, t2, d_min, 1.0 / step)
            object.__setattr__(self, "_tab", cached)  # derived data, not state
        return cached

    def accepts(self, p_flange: np.ndarray, z_flange: np.ndarray) -> np.ndarray:
        """Whether flange positions (n, 3) with z axes (n, 3) pass all three tests.

        The two angle limits come from a table over the shell (:meth:`limits`, each entry
        the least over its bin, so the table never rejects what the formulas accept).
        """
        t = self.tol
        v = p_flange - self.wrist_offset_m * z_flange - self.shoulder
        d = np.sqrt(np.einsum("ni,ni->n", v, v))
        d_min, d_max = self.shell_m
        ok = (d >= d_min - t) & (d <= d_max + t)
        t6, t2, d0, inv = self._table()
        k = np.clip(((d - d0) * inv).astype(np.int64), 0, len(t6) - 1)
        # z . u >= lim6 and u_z >= lim2 with u = v / d, multiplied through by d > 0.
        ok &= np.einsum("ni,ni->n", z_flange, v) >= t6[k] * d
        ok &= v[:, 2] >= t2[k] * d
        return ok


@dataclass(frozen=True)
class CapabilityMap:
    """Reachable flange orientations per voxel, with manipulability and capacity bounds.

    Two summaries of the orientations sampled in each voxel:

    * the paper's (Sec. 7.3, Fig. 22): for each flange axis k (x, y, z), a principal axis
      ``axis[v, k]`` and two angles ``beta[v, k] = (beta_1, beta_2)`` such that every sample's
      axis k lies between the cones of half-angles beta_1 and beta_2 about it. Compact, but
      it treats the three axes independently and so accepts many orientations no
      configuration reaches;
    * an orientation-cell occupancy ``cells[v]`` over :class:`OrientationBins` (z direction x
      roll), pooled over neighbouring voxels, used for full-pose queries. It captures how the
      axes go together and is what keeps overprediction low.

    Attributes:
        grid: the voxel grid (robot base frame).
        bins: the orientation cells.
        count: samples per voxel, (V,).
        manipulability: mean manipulability of the voxel's samples, (V,).
        axis: principal axes, (V, 3, 3) as [voxel, flange axis, xyz].
        beta: angle bounds (rad), (V, 3, 2).
        cells: packed occupancy bits of the orientation cells, (V, ceil(n_cells / 8)) uint8.
        speed_mps: the largest flange speed that some sampled configuration in the voxel can
            produce in every direction within the joint speed limits (m/s), (V,).
        force_n: the largest flange force that some sampled configuration in the voxel can
            apply in every direction within the joint torque limits, gravity aside (N), (V,).
        margin_rad: angular slack added to beta at query time (sampling is finite).
        min_manipulability: voxels whose mean manipulability is below this are unreachable
            (the singularity filter of Sec. 7.3).
        meta: build parameters and robot description.
        bounds: the arm's exact reach conditions (:class:`ArmBounds`), applied by every
            query before the voxel summaries; None applies none.
    """

    grid: VoxelGrid
    bins: OrientationBins
    count: np.ndarray
    manipulability: np.ndarray
    axis: np.ndarray
    beta: np.ndarray
    cells: np.ndarray
    speed_mps: np.ndarray
    force_n: np.ndarray
    margin_rad: float = np.deg2rad(2.0)
    min_manipulability: float = 0.0
    meta: dict | None = None
    bounds: ArmBounds | None = None

    def __post_init__(self) -> None:
        V = self.grid.size
        shapes = {
            "count": (V,),
            "manipulability": (V,),
            "axis": (V, 3, 3),
            "beta": (V, 3, 2),
            "cells": (V, (self.bins.n_cells + 7) // 8),
            "speed_mps": (V,),
            "force_n": (V,),
        }
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape:
                raise LayupError(f"capability map {name} must have shape {shape}")
        if self.margin_rad < 0.0 or self.min_manipulability < 0.0:
            raise LayupError("margin_rad and min_manipulability must be >= 0")

    @property
    def reachable(self) -> np.ndarray:
        """(V,) bool: voxels in the map with enough mean manipulability.

        A voxel is in the map when it or (dilated maps) a neighbour was sampled; its mean
        manipulability is then positive.
        """
        cached = self.__dict__.get("_reachable")
        if cached is None:
            m = self.manipulability
            cached = (m > 0.0) & (m >= self.min_manipulability)
            object.__setattr__(self, "_reachable", cached)  # derived data, not state
        return cached

    def with_filter(
        self, min_manipulability: float | None = None, margin_rad: float | None = None
    ) -> CapabilityMap:
        """Return the same map with another singularity filter or angular margin."""
        return dataclasses.replace(
            self,
            margin_rad=self.margin_rad if margin_rad is None else margin_rad,
            min_manipulability=(
                self.min_manipulability if min_manipulability is None else min_manipulability
            ),
        )

    def _voxels(
        self, p_base: np.ndarray, z_base: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        v = self.grid.index(p_base)
        vv = np.where(v >= 0, v, 0)
        ok = (v >= 0) & self.reachable[vv]
        if z_base is not None and self.bounds is not None:
            ok &= self.bounds.accepts(np.asarray(p_base, dtype=float), z_base)
        return vv, ok

    def accepts(self, T_base_flange: np.ndarray) -> np.ndarray:
        """Return whether each flange pose (n, 4, 4) (or one (4, 4)) lies in the map.

        It must pass the arm's exact reach conditions (:class:`ArmBounds`) and its
        orientation cell must have been reached in or next to its voxel. Without bounds each
        flange axis must also lie within the voxel's cones; with them the cones reject
        nothing more (none of 8000 random poses that bounds and cells accept), so the
        full-pose query skips them and stays a few hundred nanoseconds. :meth:`accepts_axes`
        is the paper's cone test on its own.
        """
        T = np.asarray(T_base_flange, dtype=float)
        single = T.ndim == 2
        T = T.reshape(-1, 4, 4)
        if self.bounds is None:
            ok = self.accepts_reference(T)
        else:
            ok = _accepts(np.ascontiguousarray(T), *self._kernel_args())
        return bool(ok[0]) if single else ok

    def accepts_reference(self, T_base_flange: np.ndarray) -> np.ndarray:
        """:meth:`accepts` of poses (n, 4, 4) in numpy (the compiled query's reference)."""
        T = np.asarray(T_base_flange, dtype=float).reshape(-1, 4, 4)
        vv, ok = self._voxels(T[:, :3, 3], T[:, :3, 2])
        c = self.bins.cells(T[:, :3, :3])
        ok &= ((self.cells[vv, c >> 3] >> (7 - (c & 7))) & 1).astype(bool)
        if self.bounds is None:
            ok &= self._in_cones(vv, T[:, :3, :3], (0, 1, 2))
        return ok

    def _kernel_args(self) -> tuple:
        cached = self.__dict__.get("_kargs")
        if cached is None:
            b, g, bins = self.bounds, self.grid, self.bins
            t6, t2, d0, inv = b._table()
            _, e1, e2 = bins._frames()
            table = bins.__dict__["_cache"][3]
            cached = (
                np.asarray(g.origin, dtype=float), float(g.voxel_m),
                np.array(g.shape, dtype=np.int64), np.ascontiguousarray(self.reachable),
                np.asarray(b.shoulder, dtype=float), float(b.wrist_offset_m),
                float(b.shell_m[0]), float(b.shell_m[1]), float(b.tol),
                np.ascontiguousarray(t6), np.ascontiguousarray(t2), float(d0), float(inv),
                np.ascontiguousarray(table), np.ascontiguousarray(e1),
                np.ascontiguousarray(e2), int(bins.n_roll), np.ascontiguousarray(self.cells),
            )  # fmt: skip
            object.__setattr__(self, "_kargs", cached)  # derived data, not state
        return cached

    def shell_margin(self, T_base_flange: np.ndarray) -> np.ndarray:
        """The wrist centre's depth inside the reachable shell (m) of flange poses (n, 4, 4).

        See :meth:`ArmBounds.shell_margin`; infinite when the map has no bounds.
        """
        T = np.asarray(T_base_flange, dtype=float).reshape(-1, 4, 4)
        if self.bounds is None:
            return np.full(len(T), np.inf)
        return self.bounds.shell_margin(T[:, :3, 3], T[:, :3, 2])

    def accepts_direction(self, p_base: np.ndarray, z_base: np.ndarray) -> np.ndarray:
        """Return whether the flange z axis can point along ``z_base`` (n, 3) at ``p_base``.

        Any roll about the axis will do: the query of an approach cone (Sec. 7.8.2).
        """
        vv, ok = self._voxels(p_base, np.asarray(z_base, dtype=float))
        k = self.bins.direction_bins(z_base)
        bits = np.unpackbits(self.cells[vv], axis=1)[:, : self.bins.n_cells]
        rolls = bits.reshape(len(vv), self.bins.n_directions, self.bins.n_roll)
        return ok & rolls[np.arange(len(vv)), k].any(axis=1)

    def capacity(self, p_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the speed (m/s) and force (N) bounds of the voxels at ``p_base`` (n, 3).

        Zero outside the map: a process needing more than this in a voxel cannot be served
        by any configuration the map has seen there.
        """
        vv, ok = self._voxels(p_base)
        return np.where(ok, self.speed_mps[vv], 0.0), np.where(ok, self.force_n[vv], 0.0)

    def accepts_axes(
        self, p_base: np.ndarray, R_base: np.ndarray, axes: tuple[int, ...] = (2,)
    ) -> np.ndarray:
        """Return whether flange positions (n, 3) with rotations (n, 3, 3) fit the cones.

        The paper's test: each listed flange axis (0: x, 1: y, 2: z) must lie within its
        voxel's band [beta_1 - margin, beta_2 + margin] about the principal axis.
        """
        R_base = np.asarray(R_base, dtype=float)
        vv, ok = self._voxels(p_base, R_base[:, :, 2])
        return ok & self._in_cones(vv, R_base, axes)

    def _in_cones(self, vv: np.ndarray, R_base: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
        cos_lo, cos_hi, axis = self._cone_cosines()
        ax = list(axes)
        # c[n, k]: cosine between flange axis k and the voxel's principal axis k. Angles in
        # [0, pi] order opposite to their cosines: no arccos per query.
        c = np.einsum("nkc,nck->nk", axis[vv][:, ax], R_base[:, :, ax])
        return np.all((c <= cos_lo[vv][:, ax]) & (c >= cos_hi[vv][:, ax]), axis=1)

    def _cone_cosines(self) -> tuple[np.ndarray, np.ndarray]:
        cached = self.__dict__.get("_cos")
        if cached is None:
            m = self.margin_rad
            lo = np.cos(np.clip(self.beta[..., 0].astype(float) - m, 0.0, np.pi))
            hi = np.cos(np.clip(self.beta[..., 1].astype(float) + m, 0.0, np.pi))
            # Widen by float32 rounding of the stored axes so no sample falls off an edge.
            cached = (lo + 1e-6, hi - 1e-6, self.axis.astype(float))
            object.__setattr__(self, "_cos", cached)
        return cached

    # -- persistence ---------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the map to one compressed ``.npz`` file; returns the path."""
        path = Path(path)
        meta = dict(self.meta or {})
        meta.update(
            format_version=FORMAT_VERSION,
            voxel_m=self.grid.voxel_m,
            shape=list(self.grid.shape),
            n_directions=self.bins.n_directions,
            n_roll=self.bins.n_roll,
            margin_rad=self.margin_rad,
            min_manipulability=self.min_manipulability,
            bounds=None if self.bounds is None else self.bounds.to_json(),
        )
        keep = self.manipulability > 0.0  # only voxels in the map carry data
        with open(path, "wb") as f:
            np.savez_compressed(
                f,
                meta=np.array(json.dumps(meta)),
                origin=self.grid.origin,
                index=np.flatnonzero(keep).astype(np.int32),
                count=self.count[keep].astype(np.int32),
                manipulability=self.manipulability[keep].astype(np.float32),
                axis=self.axis[keep].astype(np.float32),
                beta=self.beta[keep].astype(np.float32),
                cells=self.cells[keep],
                speed_mps=self.speed_mps[keep].astype(np.float32),
                force_n=self.force_n[keep].astype(np.float32),
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> CapabilityMap:
        """Read a map written by :meth:`save`."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if meta.get("format_version") != FORMAT_VERSION:
                    raise LayupError(
                        f"capability map {path} has format {meta.get('format_version')}, "
                        f"expected {FORMAT_VERSION}; rebuild it"
                    )
                grid = VoxelGrid(z["origin"], float(meta["voxel_m"]), tuple(meta["shape"]))
                bins = OrientationBins(int(meta["n_directions"]), int(meta["n_roll"]))
                V = grid.size
                idx = z["index"].astype(np.int64)

                def spread(name: str, dtype: type = np.float32) -> np.ndarray:
                    data = z[name]
                    out = np.zeros((V, *data.shape[1:]), dtype=dtype)
                    out[idx] = data
                    return out

                return cls(
                    grid,
                    bins,
                    spread("count", np.int32),
                    spread("manipulability"),
                    spread("axis"),
                    spread("beta"),
                    spread("cells", np.uint8),
                    spread("speed_mps"),
                    spread("force_n"),
                    float(meta["margin_rad"]),
                    float(meta["min_manipulability"]),
                    meta,
                    None if meta.get("bounds") is None else ArmBounds.from_json(meta["bounds"]),
                )
        except (OSError, KeyError, ValueError) as exc:
            raise LayupError(f"cannot read capability map {path}: {exc}") from None


# -- building ----------------------------------------------------------------------------


def _jacobian_batch(robot: Iiwa14, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return flange poses (n, 4, 4) and flange Jacobians (n, 6, 7) (base frame)."""
    T = robot.fk_links_batch(Q)  # (n, 8, 4, 4)
    T_f = T[:, N_JOINTS] @ robot.T_link7_flange
    z = T[:, 1:, :3, 2]  # joint j axis is link j's z axis
    o = T[:, 1:, :3, 3]
    d = T_f[:, None, :3, 3] - o
    Jv = np.stack(
        [
            z[..., 1] * d[..., 2] - z[..., 2] * d[..., 1],
            z[..., 2] * d[..., 0] - z[..., 0] * d[..., 2],
            z[..., 0] * d[..., 1] - z[..., 1] * d[..., 0],
        ],
        axis=1,
    )  # (n, 3, 7)
    J = np.concatenate([Jv, np.swapaxes(z, 1, 2)], axis=1)
    return T_f, J


def _sample_stats(robot: Iiwa14, Q: np.ndarray, grid: VoxelGrid) -> dict[str, np.ndarray]:
    """Per-sample voxel, flange axes, manipulability and capacity bounds."""
    T_f, J = _jacobian_batch(robot, Q)
    sigma = np.sqrt(np.maximum(np.linalg.det(J @ np.swapaxes(J, 1, 2)), 0.0))
    Jv = J[:, :3]
    lim = robot.limits
    # Joint velocities inside the box |qd| <= qd_max include the ellipsoid ||qd / qd_max|| <= 1,
    # whose image holds a ball of radius sigma_min(Jv W): that speed is available in every
    # direction. Likewise torques: |F| <= 1 / sigma_max(D Jv^T) keeps every |tau_j| <= tau_max.
    JW = Jv * lim.qd_max
    speed = np.sqrt(np.maximum(np.linalg.eigvalsh(JW @ np.swapaxes(JW, 1, 2))[:, 0], 0.0))
    JD = Jv / lim.tau_max
    force = 1.0 / np.sqrt(np.linalg.eigvalsh(JD @ np.swapaxes(JD, 1, 2))[:, -1])
    return {
        "voxel": grid.index(T_f[:, :3, 3]),
        "axes": np.swapaxes(T_f[:, :3, :3], 1, 2).astype(np.float32),  # [n, flange axis, xyz]
        "sigma": sigma,
        "speed": speed,
        "force": force,
    }


class _Accumulator:
    """Streaming per-voxel sums (first pass) and angle extremes (second pass)."""

    def __init__(self, V: int):
        self.count = np.zeros(V, dtype=np.int64)
        self.stats_count = np.zeros(V, dtype=np.int64)
        self.sigma_sum = np.zeros(V)
        self.axis_sum = np.zeros((V, 3, 3))
        self.speed = np.zeros(V)
        self.force = np.zeros(V)
        self.beta = np.empty((V, 3, 2))
        self.beta[..., 0] = np.inf
        self.beta[..., 1] = -np.inf

    def add_stats(self, s: dict[str, np.ndarray]) -> None:
        keep = s["voxel"] >= 0
        v = s["voxel"][keep]
        V = len(self.count)
        self.stats_count += np.bincount(v, minlength=V)
        self.sigma_sum += np.bincount(v, weights=s["sigma"][keep], minlength=V)
        np.maximum.at(self.speed, v, s["speed"][keep])
        np.maximum.at(self.force, v, s["force"][keep])

    def add_orientations(self, v: np.ndarray, axes: np.ndarray) -> None:
        """Count samples and sum their axes; ``axes`` is (n, flange axis, xyz)."""
        V = len(self.count)
        self.count += np.bincount(v, minlength=V)
        for k in range(3):
            for c in range(3):
                self.axis_sum[:, k, c] += np.bincount(v, weights=axes[:, k, c], minlength=V)

    def principal_axes(self) -> np.ndarray:
        norm = np.linalg.norm(self.axis_sum, axis=2, keepdims=True)
        # Samples that cancel out (a full sphere of directions) get any axis; beta covers it.
        fallback = np.broadcast_to(np.eye(3), self.axis_sum.shape)
        return np.where(norm > 1e-9, self.axis_sum / np.maximum(norm, 1e-300), fallback)

    def add_angles(self, voxel: np.ndarray, axes: np.ndarray, axis: np.ndarray) -> None:
        keep = voxel >= 0
        v = voxel[keep]
        ax = axes[keep]
        for k in range(3):
            ang = np.arccos(np.clip(np.einsum("ni,ni->n", ax[:, k], axis[v, k]), -1.0, 1.0))
            np.minimum.at(self.beta[:, k, 0], v, ang)
            np.maximum.at(self.beta[:, k, 1], v, ang)


_OFFSETS = [
    (dx, dy, dz)
    for dx in (-1, 0, 1)
    for dy in (-1, 0, 1)
    for dz in (-1, 0, 1)
    if (dx, dy, dz) != (0, 0, 0)
]


def _shifted(a: np.ndarray, d: tuple[int, int, int], fill: float) -> np.ndarray:
    """Return ``a`` (grid shape + trailing dims) with out[i] = a[i + d], ``fill`` outside."""
    out = np.full_like(a, fill)
    src, dst = [], []
    for k, n in zip(d, a.shape[:3], strict=True):
        src.append(slice(max(k, 0), n + min(k, 0)))
        dst.append(slice(max(-k, 0), n + min(-k, 0)))
    out[tuple(dst)] = a[tuple(src)]
    return out


def _pool(
    grid: VoxelGrid,
    count: np.ndarray,
    axis: np.ndarray,
    beta: np.ndarray,
    cells: np.ndarray,
    manipulability: np.ndarray,
    speed: np.ndarray,
    force: np.ndarray,
    pool: str,
    dilate: bool,
) -> tuple[np.ndarray, ...]:
    """Widen each voxel's summaries by its neighbours' (and give empty edge voxels theirs).

    A voxel's finite sample misses orientations that a fresh configuration ending in it may
    have; its neighbours' samples hold most of them, as reachable orientations change little
    over a voxel. Cells are OR-ed; cones are widened to hold every neighbour's band, moved to
    this voxel's principal axis by the triangle inequality (a direction within [b1, b2] of
    axis a' lies within [b1 - t, b2 + t] of axis a, t = angle(a, a')). With ``dilate``, an
    empty voxel next to sampled ones takes their pooled summaries too (the workspace's edge
    voxels that sampling happened to miss); the arm's exact bounds then trim what that adds.

    Returns:
        ``(axis, beta, cells, manipulability, speed, force)`` pooled; a voxel is in the map
        when its manipulability is positive.
    """
    shape = grid.shape
    occ = (count > 0).reshape(shape)
    pooled = set(_OFFSETS if pool == "all" else [d for d in _OFFSETS if sum(map(abs, d)) == 1])
    if pool == "none":
        pooled = set()
    new = np.zeros(shape, dtype=bool)
    A = axis.reshape(*shape, 3, 3).astype(float)
    target = occ.copy()
    if dilate:
        near = np.zeros(shape, dtype=bool)
        a_sum = np.zeros_like(A)
        m_sum = np.zeros(shape)
        n_nb = np.zeros(shape)
        sp = np.zeros(shape)
        fo = np.zeros(shape)
        M, S, F = (x.reshape(shape).astype(float) for x in (manipulability, speed, force))
        for d in _OFFSETS:
            on = _shifted(occ, d, False)
            near |= on
            a_sum += np.where(on[..., None, None], _shifted(A, d, 0.0), 0.0)
            m_sum += np.where(on, _shifted(M, d, 0.0), 0.0)
            n_nb += on
            sp = np.maximum(sp, np.where(on, _shifted(S, d, 0.0), 0.0))
            fo = np.maximum(fo, np.where(on, _shifted(F, d, 0.0), 0.0))
        new = near & ~occ
        norm = np.linalg.norm(a_sum, axis=-1, keepdims=True)
        a_new = np.where(norm > 1e-9, a_sum / np.maximum(norm, 1e-300), np.eye(3))
        A = np.where(new[..., None, None], a_new, A)
        M = np.where(new, m_sum / np.maximum(n_nb, 1), M)
        S = np.where(new, sp, S)
        F = np.where(new, fo, F)
        manipulability, speed, force = (x.ravel() for x in (M, S, F))
        target |= new
    B = beta.reshape(*shape, 3, 2).astype(float)
    lo = np.where(occ[..., None], B[..., 0], np.inf)
    hi = np.where(occ[..., None], B[..., 1], -np.inf)
    lo0, hi0 = lo.copy(), hi.copy()
    C = cells.reshape(*shape, -1)
    out = C.copy()
    for d in _OFFSETS:
        # Sampled voxels pool from the ``pool`` neighbours, dilated ones from all 26.
        on = ((target if d in pooled else new) & _shifted(occ, d, False))[..., None]
        An = _shifted(axis.reshape(*shape, 3, 3).astype(float), d, 0.0)
        t = np.arccos(np.clip(np.einsum("...kc,...kc->...k", A, An), -1.0, 1.0))
        lo = np.where(on, np.minimum(lo, _shifted(lo0, d, np.inf) - t), lo)
        hi = np.where(on, np.maximum(hi, _shifted(hi0, d, -np.inf) + t), hi)
        out |= on & _shifted(C, d, False)
    keep = target[..., None]
    beta = np.stack(
        [
            np.where(keep, np.clip(lo, 0.0, np.pi), 0.0),
            np.where(keep, np.clip(hi, 0.0, np.pi), 0.0),
        ],
        axis=-1,
    ).reshape(-1, 3, 2)
    return A.reshape(-1, 3, 3), beta, out.reshape(cells.shape), manipulability, speed, force


def _dilate_directions(cells: np.ndarray, bins: OrientationBins, factor: float) -> np.ndarray:
    """OR each direction bin's cells (every roll) with those of its neighbouring directions.

    Neighbours are the directions within ``factor`` times the median spacing of the bins. A
    voxel's few hundred samples leave direction bins next to reached ones unmarked although
    the arm reaches them; the arm's exact bounds and the cones keep what this adds small.
    """
    if factor <= 0.0:
        return cells
    d, _, _ = bins._frames()
    ang = np.arccos(np.clip(d @ d.T, -1.0, 1.0))
    np.fill_diagonal(ang, np.inf)
    near = ang < factor * float(np.median(ang.min(axis=1)))
    c = cells.reshape(len(cells), bins.n_directions, bins.n_roll)
    out = c.copy()
    for k in range(bins.n_directions):
        nb = np.flatnonzero(near[k])
        if len(nb):
            out[:, k] |= c[:, nb].any(axis=1)
    return out.reshape(cells.shape)


def _neighbour_mean(counts: np.ndarray) -> np.ndarray:
    """Mean of the 26 neighbours' counts on a 3-D grid (edges padded with zeros)."""
    pad = np.pad(counts.astype(float), 1)
    total = np.zeros_like(counts, dtype=float)
    nx, ny, nz = counts.shape
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if dx == dy == dz == 0:
                    continue
                total += pad[1 + dx : 1 + dx + nx, 1 + dy : 1 + dy + ny, 1 + dz : 1 + dz + nz]
    return total / 26.0


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniformly distributed rotations (n, 3, 3) from unit quaternions."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _ik_samples(
    robot: Iiwa14,
    grid: VoxelGrid,
    voxels: np.ndarray,
    per_voxel: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Solve IK at voxel centres for random orientations; return the configurations found."""
    from plans.robot.ik import ConstrainedIk, IkSettings, IkTarget

    settings = IkSettings(
        position_tol_m=1e-4, orientation_tol_rad=1e-3, max_restarts=1, max_iterations=40
    )
    ik = ConstrainedIk(robot, settings, seed=rng)
    found = []
    centers = grid.centers(voxels)
    for c in centers:
        for R in _random_rotations(rng, per_voxel):
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = c
            res = ik.solve(IkTarget(T), robot.random_configurations(rng, 1)[0])
            if res.success:
                found.append(res.q)
    return np.array(found).reshape(-1, N_JOINTS)


def sample_chunk(robot: Iiwa14, n_samples: int, seed: int, chunk: int, k: int) -> np.ndarray:
    """Return chunk ``k`` of the random joint samples a build with these arguments uses."""
    m = min(chunk, n_samples - k * chunk)
    # A salt keeps the build's streams apart from generators seeded with plain integers
    # (SeedSequence(0) and SeedSequence([0, 0]) are the same stream).
    return robot.random_configurations(np.random.default_rng([seed, _SALT_SAMPLES, k]), m)


def build_capability_map(
    robot: Iiwa14,
    n_samples: int = 10_000_000,
    n_stats: int = 1_000_000,
    voxel_m: float = 0.05,
    bins: OrientationBins | None = None,
    seed: int = 0,
    chunk: int = 200_000,
    fill_voxels: int = 300,
    boundary_voxels: int = 300,
    ik_per_voxel: int = 3,
    pool: str = "all",
    dilate: bool = True,
    dilate_directions: float = 1.3,
    densify: int = 2_000_000,
    densify_below: int = 300,
    margin_rad: float = np.deg2rad(2.0),
    min_manipulability: float = 0.0,
    progress: Progress | None = None,
) -> CapabilityMap:
    """Build the map (Sec. 7.3): random joint sampling, uniformity fill, boundary sampling.

    Args:
        robot: the arm; the map is of its flange, so it holds for any tool.
        n_samples: random joint configurations, uniform within the joint limits, for the
            orientation summaries (flange FK only, cheap).
        n_stats: how many of them also give Jacobian statistics (manipulability, speed and
            force capacity).
        voxel_m: voxel edge (m).
        bins: orientation cells (default 64 directions x 8 rolls).
        seed: seed of every random draw; the same arguments give the same map.
        chunk: configurations per batch (memory: about 1 kB per configuration).
        fill_voxels: at most this many sparse voxels (far fewer samples than their
            neighbours) get IK samples over random orientations at their centres.
        boundary_voxels: at most this many empty voxels next to reached ones are probed by
            IK, so the workspace boundary is confirmed rather than left to chance.
        ik_per_voxel: orientations tried per filled or probed voxel.
        pool: orientation cells and cones pooled from "none", the 6 "faces" or "all" 26
            neighbours (reachable orientations change smoothly with position; a finite
            sample of one voxel misses some that its neighbours' samples hold).
        dilate: give empty voxels next to sampled ones their neighbours' pooled summaries
            (edge voxels that sampling missed); the arm's exact bounds trim the excess.
        dilate_directions: mark the direction bins within this many bin spacings of a
            reached one as reached too (0 turns this off).
        densify: extra samples drawn by perturbing, by 0.05 rad per joint, samples of voxels
            with fewer than ``densify_below`` samples (0 turns this off).
        densify_below: what counts as a thinly sampled voxel.
        margin_rad: angular slack of the paper's cones at query time.
        min_manipulability: singularity filter applied at query time.
        progress: called with (stage, fraction done) as the build proceeds.

    Returns:
        The map.
    """
    if n_samples < 1 or chunk < 1 or not voxel_m > 0.0:
        raise LayupError("n_samples and chunk must be >= 1 and voxel_m positive")
    if pool not in ("none", "faces", "all"):
        raise LayupError(f"pool must be 'none', 'faces' or 'all', got {pool!r}")
    b = _MapBuild(robot, bins or OrientationBins(), n_samples, min(n_stats, n_samples), voxel_m,
                  seed, chunk, progress or (lambda stage, frac: None))  # fmt: skip
    b.sample()
    sparse, boundary, Q_extra = b.fill_and_probe(fill_voxels, boundary_voxels, ik_per_voxel)
    axis = b.acc.principal_axes()
    seeds = b.cones(axis, Q_extra, densify_below if densify > 0 else 0)
    if densify > 0 and len(seeds):
        b.densify(axis, seeds, densify)
    acc, grid = b.acc, b.grid
    occupied = acc.count > 0
    beta = np.where(occupied[:, None, None], acc.beta, 0.0)
    stats_n = np.maximum(acc.stats_count, 1)
    manip = np.where(acc.stats_count > 0, acc.sigma_sum / stats_n, 0.0)
    axis, beta, occupied_cells, manip, speed, force = _pool(
        grid, acc.count, axis, beta, b.occupied_cells, manip, acc.speed, acc.force, pool, dilate
    )
    occupied_cells = _dilate_directions(occupied_cells, b.bins, dilate_directions)
    meta = {
        "robot": "kuka_lbr_iiwa_14_r820",
        "T_link7_flange": robot.T_link7_flange.tolist(),
        "q_max_rad": robot.limits.q_max.tolist(),
        "n_samples": n_samples,
        "n_stats": b.n_stats,
        "n_ik_samples": int(len(Q_extra)),
        "seed": seed,
        "pool": pool,
        "dilate": dilate,
        "dilate_directions": dilate_directions,
        "densify": densify,
        "sparse_voxels_filled": int(len(sparse)),
        "boundary_voxels_probed": int(len(boundary)),
    }
    return CapabilityMap(
        grid,
        b.bins,
        acc.count.astype(np.int32),
        manip.astype(np.float32),
        axis.astype(np.float32),
        beta.astype(np.float32),
        np.packbits(occupied_cells, axis=1),
        speed.astype(np.float32),
        force.astype(np.float32),
        margin_rad,
        min_manipulability,
        meta,
        ArmBounds.of(robot),
    )


class _MapBuild:
    """The stages of :func:`build_capability_map`, on one accumulator and one grid.

    The joint samples are drawn again chunk by chunk in each pass (the same draws: the
    chunks are seeded), so memory stays at one chunk; the IK samples and the thin voxels'
    seeds are passed from stage to stage explicitly.
    """

    def __init__(self, robot: Iiwa14, bins: OrientationBins, n_samples: int, n_stats: int,
                 voxel_m: float, seed: int, chunk: int, report: Progress) -> None:  # fmt: skip
        self.robot, self.bins, self.n_samples, self.n_stats = robot, bins, n_samples, n_stats
        self.seed, self.chunk, self.report = seed, chunk, report
        reach = 0.42 + 0.40 + 0.126 + 0.05  # shoulder to flange, plus a voxel of slack
        self.grid = VoxelGrid.around(np.array([0.0, 0.0, 0.36]), reach, voxel_m)
        self.n_chunks = int(np.ceil(n_samples / chunk))
        self.acc = _Accumulator(self.grid.size)
        self.occupied_cells = np.zeros((self.grid.size, bins.n_cells), dtype=bool)
        self.rng = np.random.default_rng([seed, _SALT_IK])

    def chunk_q(self, k: int) -> np.ndarray:
        """The ``k``-th chunk of the uniform joint samples."""
        return sample_chunk(self.robot, self.n_samples, self.seed, self.chunk, k)

    def _orientations(self, Q: np.ndarray) -> None:
        T = self.robot.fk_batch(Q)
        v = self.grid.index(T[:, :3, 3])
        keep = v >= 0
        self.acc.add_orientations(v[keep], np.swapaxes(T[keep, :3, :3], 1, 2))
        self.occupied_cells[v[keep], self.bins.cells(T[keep, :3, :3])] = True

    def sample(self) -> None:
        """Random joint sampling: orientation summaries, and Jacobian statistics for some."""
        done = 0
        for k in range(self.n_chunks):
            Q = self.chunk_q(k)
            if done < self.n_stats:
                self.acc.add_stats(_sample_stats(self.robot, Q[: self.n_stats - done], self.grid))
                done += min(len(Q), self.n_stats - done)
            self._orientations(Q)
            self.report("sampling", (k + 1) / self.n_chunks)

    def fill_and_probe(self, fill_voxels: int, boundary_voxels: int, ik_per_voxel: int):
        """IK samples in sparse voxels (uniformity fill) and empty ones beside reached ones.

        Returns ``(sparse voxels, probed boundary voxels, the IK samples (n, 7))``.
        """
        acc, grid = self.acc, self.grid
        near = _neighbour_mean(acc.count.reshape(grid.shape)).ravel()
        sparse = np.flatnonzero((acc.count > 0) & (acc.count < 0.25 * near))
        sparse = sparse[np.argsort(acc.count[sparse] - near[sparse])][:fill_voxels]
        self.report("uniformity fill", 0.0)
        extra = [_ik_samples(self.robot, grid, sparse, ik_per_voxel, self.rng)]
        self.report("uniformity fill", 1.0)
        empty_next = np.flatnonzero((acc.count == 0) & (near > 0))
        boundary = empty_next[np.argsort(-near[empty_next])][:boundary_voxels]
        self.report("boundary", 0.0)
        extra.append(_ik_samples(self.robot, grid, boundary, ik_per_voxel, self.rng))
        self.report("boundary", 1.0)
        Q_extra = np.concatenate(extra)
        if len(Q_extra):
            acc.add_stats(_sample_stats(self.robot, Q_extra, grid))
            self._orientations(Q_extra)
        return sparse, boundary, Q_extra

    def _angles(self, Q: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """Cone angles about ``axis`` of samples ``Q``; returns their voxels (-1 outside)."""
        T = self.robot.fk_batch(Q)
        v = self.grid.index(T[:, :3, 3])
        self.acc.add_angles(v, np.swapaxes(T[:, :3, :3], 1, 2), axis)
        # Voxels reached only outside the Jacobian subset get their statistics here.
        missing = (v >= 0) & (self.acc.stats_count[np.maximum(v, 0)] == 0)
        if missing.any():
            self.acc.add_stats(_sample_stats(self.robot, Q[missing], self.grid))
        return v

    def cones(self, axis: np.ndarray, Q_extra: np.ndarray, thin_below: int) -> np.ndarray:
        """The orientation cones about ``axis`` over every sample.

        Returns the samples that reached voxels with fewer than ``thin_below`` samples (the
        seeds of :meth:`densify`; none when it is 0).
        """
        thin = (self.acc.count > 0) & (self.acc.count < thin_below)
        seeds = []
        for k in range(self.n_chunks + 1):
            Q = self.chunk_q(k) if k < self.n_chunks else Q_extra
            if len(Q):
                v = self._angles(Q, axis)
                if thin_below > 0:
                    seeds.append(Q[(v >= 0) & thin[np.maximum(v, 0)]])
            self.report("orientation cones", min(k + 1, self.n_chunks) / self.n_chunks)
        return np.concatenate(seeds) if seeds else np.zeros((0, 7))

    def densify(self, axis: np.ndarray, seeds: np.ndarray, n: int) -> None:
        """Thinly sampled voxels (the workspace's edges), densified by small perturbations.

        ``n`` samples, each a seed moved by 0.05 rad per joint: cheap, and exactly where
        uniform sampling leaves orientations unseen. Their cones are taken about ``axis``.
        """
        rng, lim = self.rng, self.robot.limits
        seeds = seeds[rng.permutation(len(seeds))[: max(1, n // 4)]]
        for start in range(0, n, self.chunk):
            m = min(self.chunk, n - start)
            base = seeds[rng.integers(0, len(seeds), m)]
            Q = np.clip(base + rng.normal(0.0, 0.05, base.shape), lim.q_min, lim.q_max)
            T = self.robot.fk_batch(Q)
            v = self.grid.index(T[:, :3, 3])
            keep = v >= 0
            self.acc.count += np.bincount(v[keep], minlength=self.grid.size)
            self.occupied_cells[v[keep], self.bins.cells(T[keep, :3, :3])] = True
            self._angles(Q, axis)
            self.report("edge densification", min(start + m, n) / n)


def default_cache_path() -> Path:
    """Where the planner keeps its map: ``$XDG_CACHE_HOME/layup`` (default ``~/.cache``)."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(root) / "layup" / f"iiwa14-capability-v{FORMAT_VERSION}.npz"


def load_or_build(
    path: str | Path, robot: Iiwa14, progress: Progress | None = None, **build_args
) -> CapabilityMap:
    """Load the cached map at ``path``, or build and save it there on first use."""
    path = Path(path)
    if path.exists():
        return CapabilityMap.load(path)
    cmap = build_capability_map(robot, progress=progress, **build_args)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    cmap.save(tmp)
    tmp.replace(path)  # a crash mid-write never leaves a truncated cache behind
    return cmap


@njit(cache=True)
def _octant(s: float, c: float) -> int:
    """The bin of ``atan2(s, c)`` among 8 equal ones over ``[-pi, pi)``, by comparisons."""
    if s >= 0.0:
        if s < c:
            return 4
        if c > 0.0:
            return 5
        return 6 if -c < s else 7
    if c < s:
        return 0
    if c < 0.0:
        return 1
    return 2 if c < -s else 3


def _octant_np(s: np.ndarray, c: np.ndarray) -> np.ndarray:
    """:func:`_octant` of arrays, with the same comparisons."""
    up = np.where(s < c, 4, np.where(c > 0.0, 5, np.where(-c < s, 6, 7)))
    down = np.where(c < s, 0, np.where(c < 0.0, 1, np.where(c < -s, 2, 3)))
    return np.where(s >= 0.0, up, down).astype(np.int64)


@njit(cache=True)
def _accepts(
    T, origin, voxel_m, shape, reachable, shoulder, wrist_m, d_min, d_max, tol, t6, t2, d0,
    inv, table, e1, e2, n_roll, cells,
):  # fmt: skip
    """:meth:`CapabilityMap.accepts` with bounds, one pose at a time in one compiled loop.

    The same tests in the same arithmetic as the numpy reference (voxel, reach shell and
    angle table, orientation cell bit), without its dozen temporary arrays per call.
    """
    n = T.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    nx, ny, nz = shape[0], shape[1], shape[2]
    half_u = 0.5 * _TABLE_U
    phi_scale = _TABLE_PHI / (2.0 * np.pi)
    for m in range(n):
        px, py, pz = T[m, 0, 3], T[m, 1, 3], T[m, 2, 3]
        i = int(math.floor((px - origin[0]) / voxel_m))
        j = int(math.floor((py - origin[1]) / voxel_m))
        k = int(math.floor((pz - origin[2]) / voxel_m))
        if not (0 <= i < nx and 0 <= j < ny and 0 <= k < nz):
            continue
        v = (i * ny + j) * nz + k
        if not reachable[v]:
            continue
        zx, zy, zz = T[m, 0, 2], T[m, 1, 2], T[m, 2, 2]
        wx = px - wrist_m * zx - shoulder[0]
        wy = py - wrist_m * zy - shoulder[1]
        wz = pz - wrist_m * zz - shoulder[2]
        d = math.sqrt(wx * wx + wy * wy + wz * wz)
        if not (d >= d_min - tol and d <= d_max + tol):
            continue
        kk = int((d - d0) * inv)
        kk = min(max(kk, 0), t6.shape[0] - 1)
        if not (zx * wx + zy * wy + zz * wz >= t6[kk] * d):
            continue
        if not (wz >= t2[kk] * d):
            continue
        iu = int((zz + 1.0) * half_u)
        ip = int((math.atan2(zy, zx) + np.pi) * phi_scale)
        iu = min(max(iu, 0), _TABLE_U - 1)
        ip = min(max(ip, 0), _TABLE_PHI - 1)
        kd = table[iu, ip]
        xx, xy, xz = T[m, 0, 0], T[m, 1, 0], T[m, 2, 0]
        sr = xx * e2[kd, 0] + xy * e2[kd, 1] + xz * e2[kd, 2]
        cr = xx * e1[kd, 0] + xy * e1[kd, 1] + xz * e1[kd, 2]
        if n_roll == 8:
            r = _octant(sr, cr)
        else:
            r = int(math.floor((math.atan2(sr, cr) + np.pi) / (2.0 * np.pi) * n_roll))
            r = min(max(r, 0), n_roll - 1)
        c = kd * n_roll + r
        out[m] = ((cells[v, c >> 3] >> (7 - (c & 7))) & 1) == 1
    return out
