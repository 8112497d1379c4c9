"""Height-field surfaces: the drapable skin of a mold as ``w = f(u, v)`` in a surface frame.

A surface frame is the mold frame turned by a fixed rotation, so that a mold with a vertical
face (built-in F) is still a graph over some plane. Queries are vectorised over points and
return analytic first derivatives; nothing here knows about plies or robots.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator, RectBivariateSpline

from plans._spline import tensor_spline

# (u, v) arrays of shape (n,) -> (w, dw/du, dw/dv), each (n,)
HeightFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


class HeightField:
    """A scalar field ``w = f(u, v)`` with its gradient; subclasses implement :meth:`eval`."""

    def eval(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(w, dw/du, dw/dv)`` at points ``u, v`` (same shape, metres)."""
        raise NotImplementedError


class AnalyticHeightField(HeightField):
    """A height field given by a vectorised function that returns its own derivatives."""

    def __init__(self, fn: HeightFn):
        self._fn = fn

    def eval(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(w, dw/du, dw/dv)``."""
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        w, wu, wv = self._fn(u, v)
        shape = np.broadcast(u, v).shape
        return (
            np.broadcast_to(w, shape).astype(float),
            np.broadcast_to(wu, shape).astype(float),
            np.broadcast_to(wv, shape).astype(float),
        )


class GridHeightField(HeightField):
    """A height field sampled on a regular grid, interpolated by a bicubic spline.

    Args:
        u0, v0: Coordinates of sample ``[0, 0]`` (m).
        step: Grid spacing (m), the same along u and v.
        w: Samples of shape ``(nv, nu)``: ``w[j, i]`` is the height at
            ``(u0 + i * step, v0 + j * step)``. Must be finite.
    """

    def __init__(self, u0: float, v0: float, step: float, w: np.ndarray):
        w = np.asarray(w, dtype=float)
        nv, nu = w.shape
        self.u = u0 + step * np.arange(nu)
        self.v = v0 + step * np.arange(nv)
        self.samples = w
        # kx=ky=3 with s=0 interpolates the samples and gives continuous slopes, which the
        # drape's root finding and the normals need; bilinear slopes jump at every cell.
        self._spline = RectBivariateSpline(self.u, self.v, w.T, kx=3, ky=3, s=0)
        # The slopes' own splines, built once (asking the spline for a derivative builds its
        # coefficients over the whole grid on every call), all evaluated by a compiled
        # routine that gives FITPACK's values bit for bit in time independent of the grid.
        du = self._spline.partial_derivative(1, 0)
        dv = self._spline.partial_derivative(0, 1)
        self._tcks = [
            (*(np.ascontiguousarray(a, dtype=float) for a in sp.tck), *sp.degrees)
            for sp in (self._spline, du, dv)
        ]

    def eval(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(w, dw/du, dw/dv)``; points outside the grid are clamped to its edge."""
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        shape = np.broadcast(u, v).shape
        uc = np.clip(np.broadcast_to(u, shape).ravel(), self.u[0], self.u[-1])
        vc = np.clip(np.broadcast_to(v, shape).ravel(), self.v[0], self.v[-1])
        w, wu, wv = (tensor_spline(*tck, uc, vc) for tck in self._tcks)
        return w.reshape(shape), wu.reshape(shape), wv.reshape(shape)


class ProfileHeightField(HeightField):
    """A height field that depends on ``v`` only: ``w = g(v)``, a generalised cylinder.

    ``g`` is a shape-preserving cubic (PCHIP) through samples of the profile, so it never
    overshoots at the ends of a fillet.
    """

    def __init__(self, v: np.ndarray, w: np.ndarray):
        self._g = PchipInterpolator(np.asarray(v, float), np.asarray(w, float), extrapolate=True)
        self._dg = self._g.derivative()
        self.v_range = (float(v[0]), float(v[-1]))

    def eval(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(w, dw/du, dw/dv)`` with ``dw/du = 0``."""
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        shape = np.broadcast(u, v).shape
        vb = np.broadcast_to(v, shape)
        return self._g(vb), np.zeros(shape), self._dg(vb)


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle ``[u_min, u_max] x [v_min, v_max]`` (m)."""

    u_min: float
    u_max: float
    v_min: float
    v_max: float

    def __post_init__(self) -> None:
        if not (self.u_max > self.u_min and self.v_max > self.v_min):
            raise ValueError(f"empty rectangle {self}")

    def contains(self, u: np.ndarray, v: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Return a boolean mask of the points inside the rectangle, grown by ``tol``."""
        return (
            (u >= self.u_min - tol)
            & (u <= self.u_max + tol)
            & (v >= self.v_min - tol)
            & (v <= self.v_max + tol)
        )


class Surface:
    """The drapable skin of a mold: a height field in a surface frame, and its domain.

    ``p_mold = R_mold_surface @ p_surface``: the surface frame shares the mold origin. For most
    molds the rotation is the identity and ``(u, v, w) = (x, y, z)``.

    Args:
        field: The height field ``w = f(u, v)``.
        drapable: Where a ply may lie, in surface coordinates (inside the bagging flange).
        R_mold_surface: Rotation (3, 3) of the surface frame in the mold frame.
    """

    def __init__(
        self,
        field: HeightField,
        drapable: Rect,
        R_mold_surface: np.ndarray | None = None,
    ):
        self.field = field
        self.drapable = drapable
        R = np.eye(3) if R_mold_surface is None else np.asarray(R_mold_surface, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9):
            raise ValueError("R_mold_surface must be a rotation matrix")
        self.R_mold_surface = R
        self.is_identity = bool(np.allclose(R, np.eye(3)))

    # --- frames -------------------------------------------------------------------------
    def to_mold(self, p_surface: np.ndarray) -> np.ndarray:
        """Map points ``(..., 3)`` from surface to mold coordinates."""
        return p_surface if self.is_identity else p_surface @ self.R_mold_surface.T

    def to_surface(self, p_mold: np.ndarray) -> np.ndarray:
        """Map points ``(..., 3)`` from mold to surface coordinates."""
        return p_mold if self.is_identity else p_mold @ self.R_mold_surface

    # --- queries in surface coordinates ---------------------------------------------------
    def point(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Return surface points ``(..., 3)`` (surface frame) above ``(u, v)``."""
        w, _, _ = self.field.eval(u, v)
        return np.stack(np.broadcast_arrays(u, v, w), axis=-1)

    def normal_surface(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Return unit outward normals ``(..., 3)`` in the surface frame."""
        _, wu, wv = self.field.eval(u, v)
        n = np.stack([-wu, -wv, np.ones_like(wu)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def gap_surface(self, p_surface: np.ndarray) -> np.ndarray:
        """Return the signed distance (m) of points ``(n, 3)`` from the surface, to first order.

        Positive above the skin. It is the distance to the tangent plane under the point, exact
        for planes and within ``O(gap**2 * curvature)`` elsewhere.
        """
        w, wu, wv = self.field.eval(p_surface[..., 0], p_surface[..., 1])
        return (p_surface[..., 2] - w) / np.sqrt(1.0 + wu**2 + wv**2)

    def project_surface(self, p_surface: np.ndarray, iterations: int = 8) -> np.ndarray:
        """Return the closest surface points to ``p_surface (n, 3)`` (surface frame).

        Gauss-Newton on ``(u, v)`` from the vertical foot point; converges in a few steps when
        the point is within a radius of curvature of the skin.
        """
        p = np.asarray(p_surface, dtype=float)
        u = p[..., 0].copy()
        v = p[..., 1].copy()
        for _ in range(iterations):
            w, wu, wv = self.field.eval(u, v)
            # residual r = (u, v, w) - p; minimise |r|^2 over (u, v)
            ru, rv, rw = u - p[..., 0], v - p[..., 1], w - p[..., 2]
            g_u = ru + rw * wu
            g_v = rv + rw * wv
            a = 1.0 + wu * wu
            b = wu * wv
            c = 1.0 + wv * wv
            det = a * c - b * b
            u = u - (c * g_u - b * g_v) / det
            v = v - (a * g_v - b * g_u) / det
        return self.point(u, v)

    # --- queries in mold coordinates -----------------------------------------------------
    def distance_mold(self, p_mold: np.ndarray) -> np.ndarray:
        """Return the unsigned distance (m) from points ``(n, 3)`` to the skin by projection."""
        p_s = self.to_surface(np.asarray(p_mold, dtype=float))
        q = self.project_surface(p_s)
        return np.linalg.norm(p_s - q, axis=-1)
