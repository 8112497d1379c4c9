"""Particle model of a ply (paper Sec. 6.3, Eq. 2): energy, analytic gradient, sparse Hessian.

Evaluates energy, derivatives and collision queries on a particle grid; it does not minimise
(``plans.drape.solver`` does) and knows a mold only through a distance-query protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp

from plans.errors import JobError
from plans.material import Material

GRAVITY_MPS2 = 9.81

# c = cos(angle) is kept this far inside (-1, 1): asin and 1 / (1 + c) are finite there, and a
# ply never gets near a fully folded or collapsed corner at a finite energy.
_COS_LIMIT = 1.0 - 1e-9

# Coefficients of the two link vectors u, v of a three-particle term over its particles
# (p0, p1, p2): u = sum_m B[0, m] x_pm, v = sum_m B[1, m] x_pm.
_B_CORNER = np.array([[-1.0, 1.0, 0.0], [-1.0, 0.0, 1.0]])  # corner at p0, links to p1, p2
_B_HINGE = np.array([[-1.0, 1.0, 0.0], [0.0, -1.0, 1.0]])  # hinge at p1 between p0 and p2


@runtime_checkable
class DistanceQuery(Protocol):
    """What the collision query needs from a mold: a distance to its surface."""

    def distance(self, p_mold: np.ndarray) -> np.ndarray:
        """Return the distance (m) of each point ``p_mold`` (shape ``(n, 3)``), shape ``(n,)``."""
        ...


@dataclass(frozen=True)
class EnergyBreakdown:
    """The terms of Eq. 2 for one ply state, J.

    Attributes:
        spring_j: Link springs.
        shear_j: Shear at the cell corners.
        bending_j: Bending at the hinges.
        gravity_j: ``m g z`` summed over all particles (z in the mold frame).
        contact_j: Soft contact penalty, zero unless a solve used one.
    """

    spring_j: float
    shear_j: float
    bending_j: float
    gravity_j: float
    contact_j: float = 0.0

    @property
    def total_j(self) -> float:
        """Sum of all terms, J."""
        return self.spring_j + self.shear_j + self.bending_j + self.gravity_j + self.contact_j

    @property
    def deformation_j(self) -> float:
        """Spring, shear and bending energy (everything but gravity and contact), J."""
        return self.spring_j + self.shear_j + self.bending_j


@dataclass(frozen=True)
class CollisionReport:
    """Which free particles are within the collision threshold of the mold (Eq. 3's ``C_c``).

    Attributes:
        colliding: Boolean mask, shape ``(rows, cols)``; True for a free particle whose
            distance to the mold is below its threshold.
        n_colliding: Number of colliding free particles ``n_c``.
        n_free: Number of free particles ``n_f``.
    """

    colliding: np.ndarray
    n_colliding: int
    n_free: int

    def __post_init__(self) -> None:
        if not 0 <= self.n_colliding <= self.n_free:
            raise ValueError(f"{self.n_colliding} colliding of {self.n_free} free particles")

    @property
    def fraction(self) -> float:
        """``n_c / n_f`` (0 when there is no free particle)."""
        return self.n_colliding / self.n_free if self.n_free else 0.0


def shear_energy_of_cos(
    c: np.ndarray, scale: float, a: float, b: float
) -> tuple[np.ndarray, ...]:
    """Symmetrised Eq. 4 shear energy of a corner and its first two derivatives in ``c``.

    With ``theta = acos(c)`` the corner angle and ``gamma = theta - pi / 2`` the shear angle,
    ``(f(theta) + f(pi - theta)) / 2 - f(pi / 2) = a exp(-b pi / 2) (cosh(b gamma) - 1)``, and
    ``gamma = -asin(c)``; the energy is even in ``c`` and smooth for ``|c| < 1``.

    Args:
        c: Cosine of the corner angle, any shape.
        scale: Multiplier (J per fit unit, already rescaled to the mesh).
        a: Eq. 4 factor ``shear_a``.
        b: Eq. 4 exponent ``shear_b``, 1/rad.

    Returns:
        ``(e, de/dc, d2e/dc2)``, each shaped like ``c``.
    """
    c = np.clip(c, -_COS_LIMIT, _COS_LIMIT)
    k = scale * a * np.exp(-b * np.pi / 2.0)
    s = np.arcsin(c)
    one_m = 1.0 - c * c
    root = np.sqrt(one_m)
    ch, sh = np.cosh(b * s), np.sinh(b * s)
    e = k * (ch - 1.0)
    d1 = k * b * sh / root
    d2 = k * (b * b * ch / one_m + b * sh * c / (one_m * root))
    return e, d1, d2


def bend_energy_of_cos(
    c: np.ndarray,
    scale: float,
    rho: float,
    delta: float,
    a1: float,
    b1: float,
    a2: float,
    b2: float,
    phi_max: float = 1.6,
) -> tuple[np.ndarray, ...]:
    """Smoothed Eq. 5 bending energy of a hinge and its first two derivatives in ``c``.

    ``c`` is the cosine of the deflection ``phi`` between the two links of the hinge (1 when
    straight). Eq. 5, ``U(theta)`` with ``theta = pi - phi`` the angle between the links, has a
    non-zero slope at straight, so as a function of positions it has a kink there and ``acos``
    makes its gradient singular. The surrogate evaluates the fit, relative to straight, at a
    smoothed deflection:

    * ``psi = 2 tan(phi / 2)``, the magnitude of the discrete curvature binormal; its square
      ``4 (1 - c) / (1 + c)`` is a rational, smooth function of ``c`` (no ``acos``), equal to
      ``phi**2`` to second order, and it grows without bound as the hinge folds flat;
    * ``psi_ref = psi * fit_link_length / link_length`` maps the mesh's hinge to the fit's mesh;
    * ``phi_s = sqrt(psi_ref**2 + delta**2) - delta`` (pseudo-Huber): quadratic, like an
      elastic beam, for ``psi_ref << delta``; the fit's deflection less ``delta`` above it;
    * ``e = scale * (U(pi - phi_s) - U(pi))``, convex and increasing in ``phi_s``;
    * beyond ``phi_s = phi_max`` (outside what a cantilever test measures) both exponentials
      continue linearly: the steep term stays a barrier against folding, but with a bounded
      stiffness, so a rough start guess does not produce forces of 1e18 N and a Hessian that
      only an enormous shift can make positive definite.

    Args:
        c: Cosine of the deflection, any shape.
        scale: Multiplier (J per fit unit, already rescaled to the mesh and the line weight).
        rho: ``fit_link_length / link_length``.
        delta: Smoothing width, rad.
        a1: Eq. 5 factor of the steep term.
        b1: Eq. 5 exponent of the steep term, 1/rad.
        a2: Eq. 5 factor of the gentle term.
        b2: Eq. 5 exponent of the gentle term, 1/rad.
        phi_max: Smoothed deflection (rad, fit mesh) above which the fit continues linearly.

    Returns:
        ``(e, de/dc, d2e/dc2)``, each shaped like ``c``.
    """
    c = np.clip(c, -_COS_LIMIT, 1.0)
    inv = 1.0 / (1.0 + c)
    rho2 = rho * rho
    q = rho2 * 4.0 * (1.0 - c) * inv
    dq = rho2 * -8.0 * inv * inv
    ddq = rho2 * 16.0 * inv * inv * inv
    r2 = q + delta * delta
    r = np.sqrt(r2)
    phi = r - delta
    dphi = 0.5 / r
    ddphi = -0.25 / (r2 * r)
    v1, s1, c1 = _exp_capped(b1 * (phi - np.pi), b1 * (phi_max - np.pi))
    v2, s2, c2 = _exp_capped(b2 * (phi - np.pi), b2 * (phi_max - np.pi))
    f = a1 * v1 + a2 * v2 - a1 * np.exp(-b1 * np.pi) - a2 * np.exp(-b2 * np.pi)
    df = a1 * b1 * s1 + a2 * b2 * s2
    ddf = a1 * b1 * b1 * c1 + a2 * b2 * b2 * c2
    e = scale * f
    d1 = scale * df * dphi * dq
    d2 = scale * (ddf * (dphi * dq) ** 2 + df * (ddphi * dq * dq + dphi * ddq))
    return e, d1, d2


def _exp_capped(z: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``exp(z)`` and its first two derivatives, continued linearly (C1) above ``cap``."""
    zc = np.minimum(z, cap)
    ez = np.exp(zc)
    over = z > cap
    val = np.where(over, ez * (1.0 + (z - cap)), ez)
    return val, ez, np.where(over, 0.0, ez)


def _angle_geometry(u: np.ndarray, v: np.ndarray):
    """Cosine of the angle between ``u`` and ``v`` (each ``(t, 3)``) and its gradients.

    Returns ``c (t,)``, ``gu, gv (t, 3)`` and what the Hessian needs besides: ``1/|u|, 1/|v|``
    ``(t,)`` and the unit vectors ``uh, vh (t, 3)``.
    """
    iu = 1.0 / np.sqrt(np.einsum("ti,ti->t", u, u))
    iv = 1.0 / np.sqrt(np.einsum("ti,ti->t", v, v))
    uh = u * iu[:, None]
    vh = v * iv[:, None]
    c = np.einsum("ti,ti->t", uh, vh)
    gu = (vh - c[:, None] * uh) * iu[:, None]
    gv = (uh - c[:, None] * vh) * iv[:, None]
    return c, gu, gv, iu, iv, uh, vh


def _outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[:, :, None] * b[:, None, :]


def _angle_blocks(hinge: bool, d1: np.ndarray, d2: np.ndarray, geom) -> np.ndarray:
    """Hessian blocks ``(t, 9, 9)`` of ``e(c)`` over a term's three particles.

    ``d1, d2`` are ``de/dc`` and ``d2e/dc2``. In the link vectors ``(u, v)`` the Hessian is
    ``e'' g g^T + e' H_c``, and every block of ``H_c`` lies in the span of the identity and
    the outer products of ``uh, vh`` (``gu, gv`` are combinations of them), so each block is two
    or three outer products of scaled vectors plus a multiple of the identity. For a corner
    ``u = x1 - x0, v = x2 - x0``; for a hinge ``u = x1 - x0, v = x2 - x1``. Block rows sum to
    zero (the energy does not change under translation), which gives the diagonal blocks.
    """
    c, gu, gv, iu, iv, uh, vh = geom
    s_u = (d1 * iu)[:, None]
    s_v = (d1 * iv)[:, None]
    k_u = d1 * c * iu * iu
    k_v = d1 * c * iv * iv
    r = d1 * iu * iv
    w2 = d2[:, None]
    a_uu = _outer(gu, w2 * gu - s_u * uh) + _outer(uh, k_u[:, None] * uh - s_u * gu)
    a_vv = _outer(gv, w2 * gv - s_v * vh) + _outer(vh, k_v[:, None] * vh - s_v * gv)
    a_uv = _outer(gu, w2 * gv) - _outer(uh, s_u * gv) - _outer(vh, r[:, None] * vh)
    di = np.arange(3)
    a_uu[:, di, di] -= k_u[:, None]
    a_vv[:, di, di] -= k_v[:, None]
    a_uv[:, di, di] += r[:, None]
    if hinge:
        b01, b02, b12 = a_uv - a_uu, -a_uv, a_uv - a_vv
    else:
        b01, b02, b12 = -(a_uu + a_uv.transpose(0, 2, 1)), -(a_uv + a_vv), a_uv
    b10, b20, b21 = b01.transpose(0, 2, 1), b02.transpose(0, 2, 1), b12.transpose(0, 2, 1)
    out = np.empty((c.shape[0], 3, 3, 3, 3))
    out[:, 0, :, 1] = b01
    out[:, 1, :, 0] = b10
    out[:, 0, :, 2] = b02
    out[:, 2, :, 0] = b20
    out[:, 1, :, 2] = b12
    out[:, 2, :, 1] = b21
    out[:, 0, :, 0] = -(b01 + b02)
    out[:, 1, :, 1] = -(b10 + b12)
    out[:, 2, :, 2] = -(b20 + b21)
    return out.reshape(-1, 9, 9)


def _grid_terms(rows: int, cols: int):
    """Index arrays of the links ``(m, 2)``, hinges ``(h, 3)`` with line weights, corners."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    links = np.concatenate(
        [
            np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], axis=1),
            np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], axis=1),
        ]
    ).reshape(-1, 2)
    # A grid line stands for a strip of ply one link wide; the two edge lines carry half of it,
    # so that the bending stiffness of a strip is proportional to its true width.
    row_w = np.ones(rows)
    col_w = np.ones(cols)
    if rows > 1:
        row_w[[0, -1]] = 0.5
    if cols > 1:
        col_w[[0, -1]] = 0.5
    hinges_x = np.stack([idx[:, :-2].ravel(), idx[:, 1:-1].ravel(), idx[:, 2:].ravel()], axis=1)
    w_x = np.repeat(row_w, max(cols - 2, 0))
    hinges_y = np.stack([idx[:-2, :].ravel(), idx[1:-1, :].ravel(), idx[2:, :].ravel()], axis=1)
    w_y = np.tile(col_w, max(rows - 2, 0))
    hinges = np.concatenate([hinges_x.reshape(-1, 3), hinges_y.reshape(-1, 3)])
    hinge_w = np.concatenate([w_x, w_y])
    p00, p01 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    p10, p11 = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    corners = np.concatenate(
        [
            np.stack([p00, p01, p10], axis=1),
            np.stack([p01, p00, p11], axis=1),
            np.stack([p10, p11, p00], axis=1),
            np.stack([p11, p10, p01], axis=1),
        ]
    ).reshape(-1, 3)
    return links, hinges, hinge_w, corners


def _dofs(particles: np.ndarray) -> np.ndarray:
    """DOF indices ``(t, 3 * k)`` of the particles ``(t, k)``, particle-major."""
    t, k = particles.shape
    return (3 * particles[:, :, None] + np.arange(3)).reshape(t, 3 * k)


class _Terms:
    """The energy terms that involve a given set of particles, with precomputed indices."""

    def __init__(self, model: PlyModel, keep: np.ndarray | None) -> None:
        links, hinges, corners = model._links, model._hinges, model._corners
        hinge_w = model._hinge_w
        if keep is not None:
            lk = keep[links].any(axis=1)
            hk = keep[hinges].any(axis=1)
            ck = keep[corners].any(axis=1)
            links, hinges, hinge_w, corners = links[lk], hinges[hk], hinge_w[hk], corners[ck]
        self.links = links
        self.hinges = hinges
        self.hinge_scale = model._bend_scale * hinge_w
        self.corners = corners
        self.link_dofs = _dofs(links)
        self.hinge_dofs = _dofs(hinges)
        self.corner_dofs = _dofs(corners)


class PlyModel:
    """Energy of a rectangular particle grid of one material (Eq. 2).

    A ply state is an array of particle positions ``x`` of shape ``(rows, cols, 3)`` in the mold
    frame (m, z up). Particle ``(r, c)`` rests at ``(c * link_m, r * link_m, 0)``; flat indices
    are row-major (``r * cols + c``) and degree of freedom ``3 * index + axis``.

    The energy of one state (J) is the sum of

    * springs: ``k * (|x_j - x_i| - L)**2`` on every Manhattan link;
    * shear: at every cell corner, the angle ``theta`` between its two links enters through the
      Eq. 4 fit made symmetric about 90 degrees, ``(f(theta) + f(pi - theta)) / 2 - f(pi / 2)``
      with ``f(theta) = shear_a * exp(-shear_b * theta)``. For a planar cell the sum over its
      four corners equals the raw fit summed over them, so the paper's numbers are kept, but
      every corner has its own minimum at 90 degrees (the raw fit at one corner per cell drives
      the cell to shear without bound);
    * bending: at every hinge (three particles in a row or column) the deflection enters the
      Eq. 5 fit through a smooth surrogate (see :func:`bend_energy_of_cos`);
    * gravity: ``m * g * z`` with ``m = areal mass * ply area / number of particles``.

    Both fits are rescaled from the material's ``fit_link_length_m`` to the mesh's link length
    so that the energy per area at a given curvature and shear angle does not depend on the mesh.

    Args:
        rows, cols: Grid shape (particles), each at least 2.
        link_m: Undeformed link length in both directions, m.
        material: Ply material; see :class:`plans.material.Material`.
        gravity_mps2: Gravitational acceleration along -z, m/s^2.

    Raises:
        JobError: On a grid too small or a non-positive link length.
    """

    def __init__(
        self,
        rows: int,
        cols: int,
        link_m: float,
        material: Material | None = None,
        *,
        gravity_mps2: float = GRAVITY_MPS2,
    ) -> None:
        if rows < 2 or cols < 2:
            raise JobError(f"ply grid {rows} x {cols} is too small; use at least 2 x 2 particles")
        if not (np.isfinite(link_m) and link_m > 0.0):
            raise JobError(f"ply link length {link_m!r} m must be positive")
        self.rows, self.cols, self.link_m = int(rows), int(cols), float(link_m)
        self.material = material if material is not None else Material()
        self.n = self.rows * self.cols
        m = self.material
        area = (self.rows - 1) * (self.cols - 1) * self.link_m**2
        self.particle_mass_kg = m.areal_mass_kg_m2 * area / self.n
        self.gravity_mps2 = float(gravity_mps2)
        self.rho = m.fit_link_length_m / self.link_m
        area_ratio = 1.0 / (self.rho * self.rho)
        self._shear_scale = m.shear_energy_scale_j * area_ratio
        self._bend_scale = m.bend_energy_scale_j * area_ratio
        self._links, self._hinges, self._hinge_w, self._corners = _grid_terms(self.rows, self.cols)
        self._all = _Terms(self, None)

    # -- geometry -------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(rows, cols)``."""
        return self.rows, self.cols

    @property
    def particle_weight_n(self) -> float:
        """Weight of one particle, N."""
        return self.particle_mass_kg * self.gravity_mps2

    def rest_positions(self) -> np.ndarray:
        """The flat undeformed ply in the plane z = 0, shape ``(rows, cols, 3)``, m."""
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        return np.stack([c * self.link_m, r * self.link_m, np.zeros_like(r, float)], axis=-1)

    def _flat(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (self.rows, self.cols, 3):
            raise ValueError(
                f"positions have shape {x.shape}; expected {(self.rows, self.cols, 3)}"
            )
        return x.reshape(self.n, 3)

    # -- public evaluation on full states ---------------------------------------------------

    def energy(self, x: np.ndarray) -> float:
        """Total energy (J) of positions ``x`` of shape ``(rows, cols, 3)``."""
        return self.energy_breakdown(x).total_j

    def energy_breakdown(self, x: np.ndarray) -> EnergyBreakdown:
        """Spring, shear, bending and gravity energy (J) of positions ``(rows, cols, 3)``."""
        parts, _, _ = self._evaluate(self._flat(x), self._all, order=0)
        return EnergyBreakdown(*parts)

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """Gradient of the energy, N, shape ``(rows, cols, 3)`` (minus the particle forces)."""
        _, g, _ = self._evaluate(self._flat(x), self._all, order=1)
        return g.reshape(self.rows, self.cols, 3)

    def hessian(self, x: np.ndarray, *, exact: bool = True) -> sp.csr_matrix:
        """Sparse Hessian of the energy, N/m, shape ``(3 n, 3 n)`` in the flat DOF order.

        Args:
            x: Positions, shape ``(rows, cols, 3)``.
            exact: If False, a compressed spring's negative transverse stiffness is clamped to
                zero (the usual positive-semidefinite spring Hessian the solver uses).
        """
        _, _, blocks = self._evaluate(self._flat(x), self._all, order=2, exact=exact)
        t = self._all
        rows_, cols_, vals = [], [], []
        for dofs, blk in zip((t.link_dofs, t.hinge_dofs, t.corner_dofs), blocks, strict=True):
            rows_.append(np.repeat(dofs, dofs.shape[1], axis=1).ravel())
            cols_.append(np.tile(dofs, (1, dofs.shape[1])).ravel())
            vals.append(blk.ravel())
        ndof = 3 * self.n
        h = sp.coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows_), np.concatenate(cols_))),
            shape=(ndof, ndof),
        )
        return h.tocsr()

    # -- the core ---------------------------------------------------------------------------

    def _evaluate(
        self,
        xf: np.ndarray,
        terms: _Terms,
        order: int,
        exact: bool = True,
        spring_scale: float = 1.0,
    ):
        """Energy parts, full gradient ``(3 n,)`` and per-term Hessian blocks of ``terms``.

        ``xf`` has shape ``(n, 3)``. Blocks are ``(links (m, 6, 6), hinges (h, 9, 9),
        corners (t, 9, 9))`` in each term's particle-major DOF order. ``spring_scale``
        multiplies the spring constant (the solver's cold-start continuation).
        """
        m = self.material
        ndof = 3 * self.n
        # Springs.
        i, j = terms.links[:, 0], terms.links[:, 1]
        d = xf[j] - xf[i]
        ell = np.sqrt(np.einsum("ti,ti->t", d, d))
        stretch = ell - self.link_m
        k = m.spring_k_n_m * spring_scale
        e_spring = float(k * np.dot(stretch, stretch))
        # Gravity over every particle (fixed ones add a constant).
        e_grav = float(self.particle_mass_kg * self.gravity_mps2 * xf[:, 2].sum())
        # Shear and bending through the cosine of the angle between two links.
        xc = xf[terms.corners]
        cu, cv = xc[:, 1] - xc[:, 0], xc[:, 2] - xc[:, 0]
        xh = xf[terms.hinges]
        hu, hv = xh[:, 1] - xh[:, 0], xh[:, 2] - xh[:, 1]
        want_h = order >= 2
        if order == 0:
            cc = _cos_only(cu, cv)
            ch = _cos_only(hu, hv)
            es = shear_energy_of_cos(cc, self._shear_scale, m.shear_a, m.shear_b)[0]
            eb = self._bend(ch, terms.hinge_scale)[0]
            parts = (e_spring, float(es.sum()), float(eb.sum()), e_grav)
            return parts, None, None
        cgeom = _angle_geometry(cu, cv)
        hgeom = _angle_geometry(hu, hv)
        cc, cgu, cgv = cgeom[:3]
        hc, hgu, hgv = hgeom[:3]
        es, ds1, ds2 = shear_energy_of_cos(cc, self._shear_scale, m.shear_a, m.shear_b)
        eb, db1, db2 = self._bend(hc, terms.hinge_scale)
        parts = (e_spring, float(es.sum()), float(eb.sum()), e_grav)

        dhat = d / ell[:, None]
        gs = (2.0 * k * stretch)[:, None] * dhat
        grad_links = np.concatenate([-gs, gs], axis=1)
        grad_corners = _spread_grad(_B_CORNER, ds1[:, None] * cgu, ds1[:, None] * cgv)
        grad_hinges = _spread_grad(_B_HINGE, db1[:, None] * hgu, db1[:, None] * hgv)
        g = np.bincount(terms.link_dofs.ravel(), grad_links.ravel(), minlength=ndof)
        g += np.bincount(terms.corner_dofs.ravel(), grad_corners.ravel(), minlength=ndof)
        g += np.bincount(terms.hinge_dofs.ravel(), grad_hinges.ravel(), minlength=ndof)
        g[2::3] += self.particle_mass_kg * self.gravity_mps2
        if not want_h:
            return parts, g, None

        dd = dhat[:, :, None] * dhat[:, None, :]
        trans = 1.0 - self.link_m / ell
        if not exact:
            trans = np.maximum(trans, 0.0)
        blk_links = _link_blocks(2.0 * k * (dd + trans[:, None, None] * (np.eye(3) - dd)))
        blk_corners = _angle_blocks(False, ds1, ds2, cgeom)
        blk_hinges = _angle_blocks(True, db1, db2, hgeom)
        blocks = (blk_links, blk_hinges, blk_corners)
        if order >= 3:
            # What clamping a compressed spring's negative transverse stiffness adds: the
            # solver switches to it when the exact Hessian is indefinite.
            fix = 2.0 * k * np.maximum(-trans, 0.0)[:, None, None] * (np.eye(3) - dd)
            return parts, g, blocks + (_link_blocks(fix),)
        return parts, g, blocks

    def _bend(self, c: np.ndarray, scale: np.ndarray):
        m = self.material
        e, d1, d2 = bend_energy_of_cos(
            c,
            1.0,
            self.rho,
            m.bend_smoothing_rad,
            m.bend_a1,
            m.bend_b1,
            m.bend_a2,
            m.bend_b2,
            m.bend_linear_above_rad,
        )
        return e * scale, d1 * scale, d2 * scale

    # -- collision --------------------------------------------------------------------------

    def collisions(
        self,
        x: np.ndarray,
        field: DistanceQuery,
        threshold_m: float | np.ndarray,
        free: np.ndarray | None = None,
    ) -> CollisionReport:
        """Free particles closer to the mold than their threshold (Eq. 3's ``n_c / n_f``).

        Args:
            x: Positions in the mold frame, shape ``(rows, cols, 3)``.
            field: Anything with ``distance(p_mold (k, 3)) -> (k,)``.
            threshold_m: One threshold (m) for every particle, or one per particle, shape
                ``(rows, cols)`` (the paper's non-uniform collision cost).
            free: Mask of the particles to test, shape ``(rows, cols)``; all when None.
        """
        xf = self._flat(x)
        free_m = np.ones(self.n, bool) if free is None else np.asarray(free, bool).reshape(-1)
        if free_m.size != self.n:
            raise ValueError(f"free mask has {free_m.size} entries; expected {self.n}")
        thr = np.broadcast_to(np.asarray(threshold_m, float), (self.rows, self.cols)).reshape(-1)
        colliding = np.zeros(self.n, bool)
        idx = np.flatnonzero(free_m)
        if idx.size:
            dist = np.asarray(field.distance(xf[idx]), float).reshape(-1)
            if dist.shape != (idx.size,):
                raise ValueError(f"distance field returned {dist.shape}; expected ({idx.size},)")
            colliding[idx] = dist < thr[idx]
        return CollisionReport(
            colliding=colliding.reshape(self.rows, self.cols),
            n_colliding=int(colliding.sum()),
            n_free=int(idx.size),
        )


def _link_blocks(hs: np.ndarray) -> np.ndarray:
    """The ``(m, 6, 6)`` blocks of two-particle terms from their ``(m, 3, 3)`` Hessian in ``d``."""
    out = np.empty((hs.shape[0], 2, 3, 2, 3))
    out[:, 0, :, 0, :] = hs
    out[:, 1, :, 1, :] = hs
    out[:, 0, :, 1, :] = -hs
    out[:, 1, :, 0, :] = -hs
    return out.reshape(-1, 6, 6)


def _cos_only(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    uv = np.einsum("ti,ti->t", u, v)
    uu = np.einsum("ti,ti->t", u, u)
    vv = np.einsum("ti,ti->t", v, v)
    return uv / np.sqrt(uu * vv)


def _spread_grad(b: np.ndarray, gu: np.ndarray, gv: np.ndarray) -> np.ndarray:
    """Per-particle gradients ``(t, 9)`` of a three-particle term from its ``d/du, d/dv``."""
    return (b[0][None, :, None] * gu[:, None, :] + b[1][None, :, None] * gv[:, None, :]).reshape(
        -1, 9
    )
