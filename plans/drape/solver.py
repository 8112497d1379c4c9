"""Quasi-static partial-drape solve: the minimum of Eq. 2 under fixed-particle boundary conditions.

Newton's method with the sparse analytic Hessian; a solve that does not converge says so in its
result rather than raising. No mold or stage logic: callers pass the mask and the positions.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg.lapack import dpbtrf as _dpbtrf
from scipy.linalg.lapack import dpbtrs as _dpbtrs
from scipy.sparse.csgraph import reverse_cuthill_mckee

from plans.drape import _kernel
from plans.drape._blas import single_threaded_blas
from plans.drape.particles import DistanceQuery, EnergyBreakdown, PlyModel, _Terms
from plans.errors import JobError


@dataclass(frozen=True)
class ContactPenalty:
    """Optional soft contact against a mold distance field (off unless passed to a solve).

    Adds ``stiffness / 2 * max(0, clearance - d(p))**2`` for every free particle, where ``d`` is
    the field's distance. Its gradient uses ``field.gradient(p) -> (n, 3)`` when the field has
    one, central differences of ``distance`` otherwise; its Hessian is the Gauss-Newton part
    ``stiffness * grad_d grad_d^T`` (the field's curvature is left out). The term keeps the
    free ply off the mold rather than reporting collisions after the fact; it changes the
    energy the grasp cost sees, so it is reported separately as ``contact_j``.

    Attributes:
        field: The mold's distance field (mold frame, m).
        clearance_m: Distance below which the penalty acts, m.
        stiffness_n_m: Penalty stiffness, N/m.
        fd_step_m: Central-difference step for the field's gradient, m.
    """

    field: DistanceQuery
    clearance_m: float = 0.002
    stiffness_n_m: float = 200.0
    fd_step_m: float = 1e-4

    def __post_init__(self) -> None:
        if not (self.clearance_m >= 0.0 and self.stiffness_n_m > 0.0 and self.fd_step_m > 0.0):
            raise JobError(
                f"contact penalty needs clearance >= 0, stiffness > 0, fd step > 0; got "
                f"{self.clearance_m}, {self.stiffness_n_m}, {self.fd_step_m}"
            )


@dataclass(frozen=True)
class SolveOptions:
    """Tuning of the Newton solve.

    Attributes:
        max_iter: Newton steps before giving up (the result then has ``converged=False``).
        gtol_rel: Converged when the largest force component on a free particle is below
            ``gtol_rel`` times one particle's weight.
        max_step_links: Largest particle displacement of one Newton step, in link lengths;
            longer steps are scaled down (a trust region in all but name).
        contact: Optional soft contact penalty.
        mask_cache: How many boundary-condition masks keep their precomputed structures
            (about 0.7 MB each at 150 free particles; a grasp search has one mask per stage
            and grasp point, 80-150 per worker on the built-in molds).
        cold_spring_scale: A cold solve first settles the ply with the spring constant scaled
            by this (1 turns the continuation off), ...
        cold_gtol_rel: ... to a force tolerance of this many particle weights.
    """

    max_iter: int = 300
    gtol_rel: float = 1e-4
    max_step_links: float = 2.0
    contact: ContactPenalty | None = None
    mask_cache: int = 256
    cold_spring_scale: float = 0.03
    cold_gtol_rel: float = 1.0

    def __post_init__(self) -> None:
        if self.mask_cache < 1:
            raise JobError(f"solve options need mask_cache >= 1; got {self.mask_cache}")
        if not (0.0 < self.cold_spring_scale <= 1.0 and self.cold_gtol_rel > 0.0):
            raise JobError(
                "solve options need 0 < cold_spring_scale <= 1 and cold_gtol_rel > 0; got "
                f"{self.cold_spring_scale}, {self.cold_gtol_rel}"
            )
        if self.max_iter < 0 or not self.gtol_rel > 0.0 or not self.max_step_links > 0.0:
            raise JobError(
                f"solve options need max_iter >= 0, gtol_rel > 0, max_step_links > 0; got "
                f"{self.max_iter}, {self.gtol_rel}, {self.max_step_links}"
            )


@dataclass(frozen=True)
class SolveResult:
    """One solved (or not) ply state.

    Attributes:
        positions: Particle positions in the mold frame, shape ``(rows, cols, 3)``, m.
        fixed: The boundary-condition mask it was solved for, shape ``(rows, cols)``.
        converged: True when the force tolerance was met.
        iterations: Newton steps taken.
        energy_j: Total energy of Eq. 2 (plus ``contact_j`` when a penalty was used), J.
        grad_norm_n: Largest force component on a free particle at the end, N.
        time_s: Wall time of the solve, including the start guess, s.
        breakdown: Energy by term.
        start: ``"cold"`` (generated guess) or ``"warm"`` (from a previous state).
        message: Why the solve stopped.
        n_free: Number of free particles.
        predictor: What a warm start from this state on the same mask needs for the
            first-order predictor: the factorised Hessian of the last Newton step (None when
            the solve did not converge). It is held by the result, not by
            the solver, so a warm start does not depend on what the solver did in between.
    """

    positions: np.ndarray
    fixed: np.ndarray
    converged: bool
    iterations: int
    energy_j: float
    grad_norm_n: float
    time_s: float
    breakdown: EnergyBreakdown
    start: str
    message: str = ""
    n_free: int = 0
    predictor: tuple | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.positions.shape != (*self.fixed.shape, 3):
            raise ValueError(
                f"positions {self.positions.shape} do not match the mask {self.fixed.shape}"
            )
        if self.start not in ("cold", "warm"):
            raise ValueError(f"start is {self.start!r}; use 'cold' or 'warm'")


_EMPTY = np.zeros(1)
_EMPTY_POS = np.zeros(1, dtype=np.int32)


class FreeObjective:
    """Energy and analytic gradient over the free DOFs of one boundary condition.

    ``x0`` is the cold-start guess, shape ``(3 nf,)``; ``fun(y)`` returns ``(energy_j,
    gradient (3 nf,))`` (the energy of the terms that involve a free particle, which differs
    from Eq. 2 by a constant); ``positions(y)`` gives the full state ``(rows, cols, 3)``.
    """

    def __init__(self, solver: DrapeSolver, plan: _MaskPlan, x: np.ndarray) -> None:
        self._solver, self._plan, self._x = solver, plan, x.copy()
        self.x0 = x[plan.free_idx].ravel().copy()

    def _full(self, y: np.ndarray) -> np.ndarray:
        x = self._x.copy()
        x[self._plan.free_idx] = np.asarray(y, float).reshape(-1, 3)
        return x

    def fun(self, y: np.ndarray) -> tuple[float, np.ndarray]:
        """Energy (J) and gradient (N) at free DOFs ``y`` of shape ``(3 nf,)``."""
        parts, g, _ = self._solver.model._evaluate(self._full(y), self._plan.terms, order=1)
        return float(sum(parts)), g[self._plan.free_dofs]

    def energy(self, y: np.ndarray) -> float:
        """Energy (J) only, at free DOFs ``y``."""
        parts, _, _ = self._solver.model._evaluate(self._full(y), self._plan.terms, order=0)
        return float(sum(parts))

    def positions(self, y: np.ndarray) -> np.ndarray:
        """Full positions ``(rows, cols, 3)`` for free DOFs ``y``."""
        return self._full(y).reshape(*self._solver.model.shape, 3)


class _BandedFactor:
    """A banded Cholesky factor in a permuted order; ``solve(b)`` works in the original order."""

    def __init__(self, chol: np.ndarray, perm: np.ndarray) -> None:
        self.chol, self.perm = chol, perm

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Return ``A^-1 b`` for ``b`` of shape ``(3 nf,)``."""
        out = np.empty_like(b)
        # LAPACK directly: scipy's cho_solve_banded adds ~20 us of checks to a ~10 us solve.
        x, info = _dpbtrs(self.chol, b[self.perm], lower=0)
        if info != 0:
            raise np.linalg.LinAlgError(f"banded triangular solve failed (info {info})")
        out[self.perm] = x
        return out


class _MaskPlan:
    """Everything about one fixed mask that does not change between solves."""

    def __init__(self, model: PlyModel, fixed: np.ndarray, lap: sp.csr_matrix) -> None:
        n = model.n
        self.fixed = fixed.copy()
        self.free_idx = np.flatnonzero(~fixed)
        self.fixed_idx = np.flatnonzero(fixed)
        nf = self.free_idx.size
        self.nf = nf
        self.free_dofs = (3 * self.free_idx[:, None] + np.arange(3)).ravel()
        self.terms = _Terms(model, ~fixed)
        self._pattern(n)
        self._band_layout(self._rows, self.indices)
        # The factorisation reads only the band's upper triangle: the other entries are sent to
        # the dump slot, and the kernel skips them (about 40 % of a Hessian's work).
        in_band = np.zeros(self.nnz + 1, bool)
        in_band[self.band_sel] = True
        self.pos_upper = np.where(in_band[self.pos], self.pos, self.nnz).astype(np.int32)
        # The grid's graph Laplacian ``lap`` gives the harmonic extension of fixed-node data
        # into the free region (start guesses) and the Poisson "sag" field.
        self.lap_fc = lap[self.free_idx][:, self.fixed_idx]
        if nf and self.fixed_idx.size:
            self.lap_ff = spla.splu(lap[self.free_idx][:, self.free_idx].tocsc())
            sag = self.lap_ff.solve(np.ones(nf))
            self.sag = sag / sag.max()
        else:
            self.lap_ff = None
            self.sag = np.zeros(nf)


    def _pattern(self, n: int) -> None:
        """CSR pattern of the free-free Hessian, and each term block entry's slot in its data.

        Every pair of particles sharing a term is a dense 3x3 block. For every entry of every
        term block (links, then hinges, then corners; ``(3 k) x (3 k)`` in particle-major DOF
        order, row-major) ``pos`` is its slot in the CSR data, or the dump slot ``nnz`` when it
        touches a fixed DOF. Compiled (:func:`_kernel.hessian_pattern`): as numpy array
        operations this was two thirds of a mask's set-up, 10 ms for 600 free particles.
        """
        nf = self.nf
        pmap = np.full(n, -1, dtype=np.int64)
        pmap[self.free_idx] = np.arange(nf)
        t = self.terms
        reds = tuple(np.ascontiguousarray(pmap[x]) for x in (t.links, t.hinges, t.corners))
        indptr, indices, pos, diag, pindptr, pindices = _kernel.hessian_pattern(reds, nf)
        self.nnz = int(indptr[-1])
        self.indptr, self.indices, self.pos = indptr, indices, pos
        self._rows = np.repeat(np.arange(3 * nf), np.diff(indptr))
        self._graph = sp.csr_matrix(
            (np.ones(pindices.size, np.int8), pindices, pindptr), shape=(nf, nf)
        )
        self.diag_block_pos = diag
        self.diag_pos = diag.reshape(nf, 3, 3)[:, [0, 1, 2], [0, 1, 2]].reshape(-1)

    def _band_layout(self, rows: np.ndarray, cols: np.ndarray) -> None:
        """Order the free DOFs for a banded Cholesky and map the CSR data into the band.

        Reverse Cuthill-McKee on the particle graph; the hinges couple particles two apart, so
        the band is about two grid lines of particles wide, and LAPACK's banded Cholesky of it
        is several times faster than a general sparse LU (measured, ~500 free particles).
        """
        ndof = 3 * self.nf
        if ndof == 0:
            self.perm = np.zeros(0, np.int64)
            self.bw, self.band_sel, self.band_flat = 0, np.zeros(0, np.int64), np.zeros(0, np.int64)
            return
        order = reverse_cuthill_mckee(self._graph, symmetric_mode=True).astype(np.int64)
        self.perm = (3 * order[:, None] + np.arange(3)).ravel()  # new DOF -> old DOF
        inv = np.empty(ndof, np.int64)
        inv[self.perm] = np.arange(ndof)
        r, c = inv[rows], inv[cols]
        upper = r <= c
        self.bw = int((c - r)[upper].max())
        self.band_sel = np.flatnonzero(upper)
        self.band_flat = (self.bw + r[upper] - c[upper]) * ndof + c[upper]

    def factor(self, data: np.ndarray, shift: float = 0.0):
        """Cholesky factor of the free Hessian given by its CSR data, plus ``shift * I``.

        Returns None when that matrix is not positive definite (the factorisation fails).
        """
        ndof = 3 * self.nf
        ab = np.zeros((self.bw + 1) * ndof)
        ab[self.band_flat] = data[self.band_sel]
        ab = ab.reshape(self.bw + 1, ndof)
        if shift:
            ab[self.bw] += shift
        chol, info = _dpbtrf(ab, lower=0, overwrite_ab=1)
        if info != 0:  # info > 0: not positive definite
            return None
        return _BandedFactor(chol, self.perm)

    def harmonic(self, values_fixed: np.ndarray) -> np.ndarray:
        """Harmonic extension of per-fixed-particle values ``(n_fixed, k)`` to the free ones."""
        return self.lap_ff.solve(-(self.lap_fc @ values_fixed))


_SADDLE_STEP = 1e-3  # a modified Newton step this many links long, with the exact Hessian
# indefinite, means a saddle (see DrapeSolver._escape)


def _grid_laplacian(model: PlyModel) -> sp.csr_matrix:
    """Graph Laplacian of the ply's links, ``(n, n)``."""
    n, links = model.n, model._links
    adj = sp.coo_matrix(
        (np.ones(2 * len(links)), (links.ravel(), links[:, ::-1].ravel())), shape=(n, n)
    ).tocsr()
    return (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()


class DrapeSolver:
    """Minimises Eq. 2 of a :class:`PlyModel` for given fixed particles.

    Newton's method on the free particles: the exact sparse Hessian when it is positive
    definite, else with compressed springs clamped, else shifted; a banded Cholesky in reverse
    Cuthill-McKee order; a backtracking line search; sagged cold starts with a soft-spring
    continuation; warm starts with a first-order predictor. See ``docs/drape-model.md``.

    Per-mask structures (term subsets, CSR pattern, band layout, Laplacian factor; a few MB for
    500 free particles) are built on the first solve with that mask and kept for the
    ``options.mask_cache`` most recent masks, so repeated solves on one stage cost only the
    Newton steps. A solver is not thread-safe: use one per thread or process.

    Args:
        model: The ply model.
        options: Solver tuning.
    """

    def __init__(self, model: PlyModel, options: SolveOptions | None = None) -> None:
        self.model = model
        self.options = options if options is not None else SolveOptions()
        self._plans: OrderedDict[bytes, _MaskPlan] = OrderedDict()
        self._lap = _grid_laplacian(model)
        self._k_scale = 1.0
        mat = model.material
        self._shear_c = _kernel.shear_constants(model._shear_scale, mat.shear_a, mat.shear_b)
        self._bend_c = _kernel.bend_constants(
            model.rho,
            mat.bend_smoothing_rad,
            mat.bend_a1,
            mat.bend_b1,
            mat.bend_a2,
            mat.bend_b2,
            mat.bend_linear_above_rad,
        )

    def _plan(self, fixed: np.ndarray) -> _MaskPlan:
        key = np.packbits(fixed).tobytes()
        plan = self._plans.get(key)
        if plan is None:
            plan = _MaskPlan(self.model, fixed, self._lap)
            self._plans[key] = plan
            if len(self._plans) > self.options.mask_cache:
                self._plans.popitem(last=False)
        else:
            self._plans.move_to_end(key)
        return plan

    def _check(self, fixed: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        fixed = np.asarray(fixed, dtype=bool)
        if fixed.shape != m.shape:
            raise JobError(f"fixed mask has shape {fixed.shape}; expected {m.shape}")
        if not fixed.any():
            raise JobError("no particle is fixed: a free ply has no equilibrium under gravity")
        targets = np.asarray(targets, dtype=float)
        if targets.shape != (*m.shape, 3):
            raise JobError(f"positions have shape {targets.shape}; expected {(*m.shape, 3)}")
        if not np.isfinite(targets[fixed]).all():
            raise JobError("prescribed positions of fixed particles must be finite")
        return fixed.reshape(-1), targets.reshape(-1, 3)

    # -- start guesses ------------------------------------------------------------------------

    def initial_guess(self, fixed: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Cold-start guess: the flat ply mapped onto the fixed nodes, then sagged under gravity.

        The flat grid is mapped by the least-squares affine map of the fixed particles' rest
        coordinates to their targets (completed by a horizontal direction when the fixed
        particles are collinear), the residual at the fixed particles is extended harmonically,
        and the free particles are lowered along the Poisson sag shape by the amount that
        minimises the energy. A straight, unsagged ply is a saddle of the energy (taut springs
        have no transverse stiffness); the sag keeps Newton away from it.

        Args:
            fixed: Mask of fixed particles, shape ``(rows, cols)``.
            targets: Positions with the fixed particles' prescribed values, ``(rows, cols, 3)``.

        Returns:
            Positions, shape ``(rows, cols, 3)``.
        """
        fixed_f, targets_f = self._check(fixed, targets)
        plan = self._plan(fixed_f)
        return self._cold(plan, targets_f).reshape(*self.model.shape, 3)

    def _cold(self, plan: _MaskPlan, targets_f: np.ndarray) -> np.ndarray:
        m = self.model
        uv = m.rest_positions().reshape(-1, 3)[:, :2]
        p_fix = targets_f[plan.fixed_idx]
        uv_fix = uv[plan.fixed_idx]
        uv_mean, p_mean = uv_fix.mean(axis=0), p_fix.mean(axis=0)
        duv, dp = uv_fix - uv_mean, p_fix - p_mean
        a_map = _affine_map(duv, dp, m.link_m, uv.mean(axis=0) - uv_mean)
        x = p_mean + (uv - uv_mean) @ a_map.T
        x[plan.fixed_idx] = p_fix
        if plan.nf == 0:
            return x
        resid = p_fix - (p_mean + duv @ a_map.T)
        x[plan.free_idx] += plan.harmonic(resid)
        self._sag(plan, x)
        return x

    def _sag(self, plan: _MaskPlan, x: np.ndarray) -> float:
        """Lower the free particles of ``x`` (in place) along the Poisson sag field.

        The amount is the one that minimises the energy; that energy is returned.
        """
        m = self.model
        span = max(m.rows, m.cols) * m.link_m
        base = x[plan.free_idx, 2].copy()

        def energy_at(alpha: float) -> float:
            x[plan.free_idx, 2] = base - alpha * plan.sag
            return self._energy0(plan, x)

        # A coarse geometric scan, then golden-section refinement around its best point.
        alphas = np.concatenate([[0.0], span * np.geomspace(1e-3, 1.0, 13)])
        vals = [energy_at(a) for a in alphas]
        k = int(np.argmin(vals))
        lo, hi = alphas[max(k - 1, 0)], alphas[min(k + 1, len(alphas) - 1)]
        g = (np.sqrt(5.0) - 1.0) / 2.0
        c1, c2 = hi - g * (hi - lo), lo + g * (hi - lo)
        f1, f2 = energy_at(c1), energy_at(c2)
        for _ in range(10):
            if f1 < f2:
                hi, c2, f2 = c2, c1, f1
                c1 = hi - g * (hi - lo)
                f1 = energy_at(c1)
            else:
                lo, c1, f1 = c1, c2, f2
                c2 = lo + g * (hi - lo)
                f2 = energy_at(c2)
        e_best, a_best = min([(vals[k], alphas[k]), (f1, c1), (f2, c2)])
        energy_at(a_best)
        return e_best

    def _warm(
        self,
        plan: _MaskPlan,
        targets_f: np.ndarray,
        prev: np.ndarray,
        predictor=None,
        solved: bool = False,
    ) -> np.ndarray:
        """The start from ``prev`` with the fixed particles moved to their targets.

        When ``prev`` is a solution on this mask (``solved``, or its ``predictor`` given), the
        free particles move by the equilibrium's first-order response to that move; otherwise
        the move is spread harmonically.
        """
        x = np.array(prev, dtype=float).reshape(-1, 3)
        if x.shape != targets_f.shape or not np.isfinite(x).all():
            raise JobError(
                f"warm start has shape {np.shape(prev)}; expected {(*self.model.shape, 3)}"
            )
        delta = targets_f[plan.fixed_idx] - x[plan.fixed_idx]
        if not (plan.nf and np.any(delta)):
            x[plan.fixed_idx] = targets_f[plan.fixed_idx]
            return x
        if not (predictor is not None or solved) or not self._predict(plan, x, delta, predictor):
            # Spread the fixed particles' move smoothly instead of stretching the links next to
            # them; Newton then starts close to the new minimum.
            x[plan.free_idx] += plan.harmonic(delta)
        x[plan.fixed_idx] = targets_f[plan.fixed_idx]
        return x

    def _predict(self, plan: _MaskPlan, x: np.ndarray, delta: np.ndarray, predictor) -> bool:
        """Move the free particles of the solution ``x`` (in place) by its first-order response.

        That is ``dx_f = -H_ff^-1 H_fc dx_c`` for the fixed particles' move ``dx_c = delta``,
        with ``H_fc dx_c`` a directional difference of the gradient. ``H_ff`` is factorised in
        ``predictor``, or else here from the exact Hessian at ``x``. Returns False when that
        Hessian does not factorise (not positive definite).

        Both gradients of the difference leave the contact penalty out: it acts on free
        particles alone. Taking the solution's total gradient instead, as before, put the
        penalty's force over the difference step into the coupling, a start thousands of
        newtons out of balance wherever the ply touched.
        """
        if predictor is None:
            predictor = plan.factor(self._evaluate2(plan, x)[2])
            if predictor is None:
                return False
        eps = 1e-6 / max(float(np.abs(delta).max()), 1e-12)
        moved = x.copy()
        moved[plan.fixed_idx] += eps * delta
        g_here = self._kern(plan, x, 1, spring_scale=1.0)[1]
        g_moved = self._kern(plan, moved, 1, spring_scale=1.0)[1]
        coupling = (g_moved - g_here)[plan.free_dofs] / eps
        x[plan.free_idx] += predictor.solve(-coupling).reshape(-1, 3)
        return True

    # -- evaluation on the free particles -------------------------------------------------------

    def _contact(self, plan: _MaskPlan, x: np.ndarray, order: int):
        pen = self.options.contact
        p = x[plan.free_idx]
        d = np.asarray(pen.field.distance(p), float).reshape(-1)
        gap = np.maximum(pen.clearance_m - d, 0.0)
        e = 0.5 * pen.stiffness_n_m * float(gap @ gap)
        if order == 0:
            return e, None, None
        act = gap > 0.0
        grad_d = np.zeros_like(p)
        if act.any():
            pa = p[act]
            if hasattr(pen.field, "gradient"):
                grad_d[act] = np.asarray(pen.field.gradient(pa), float).reshape(-1, 3)
            else:
                h = pen.fd_step_m
                for axis in range(3):
                    step = np.zeros(3)
                    step[axis] = h
                    dp = np.asarray(pen.field.distance(pa + step), float)
                    dm = np.asarray(pen.field.distance(pa - step), float)
                    grad_d[act, axis] = (dp - dm) / (2.0 * h)
        g = (-pen.stiffness_n_m * gap)[:, None] * grad_d
        hb = pen.stiffness_n_m * (act[:, None, None] * grad_d[:, :, None] * grad_d[:, None, :])
        return e, g.ravel(), hb

    def _kern(
        self,
        plan: _MaskPlan,
        x: np.ndarray,
        order: int,
        spring_scale: float | None = None,
        full: bool = False,
    ):
        """The compiled Eq. 2 over the plan's terms: ``(energy parts, grad, data, clamp)``.

        ``grad`` is over all DOFs ``(3 n,)`` (order >= 1); ``data`` and ``clamp`` are the CSR
        data of the free Hessian and of the compressed-spring clamp, ``(nnz,)`` (order 2):
        the whole symmetric matrix with ``full``, else only the entries the banded
        factorisation reads (the others zero).
        """
        m = self.model
        mat = m.material
        t = plan.terms
        k = mat.spring_k_n_m * (self._k_scale if spring_scale is None else spring_scale)
        grad = np.empty(3 * m.n) if order >= 1 else _EMPTY
        data = np.empty(plan.nnz + 1) if order >= 2 else _EMPTY
        clamp = np.empty(plan.nnz + 1) if order >= 2 else _EMPTY
        parts = _kernel.evaluate(
            np.ascontiguousarray(x, dtype=float),
            t.links,
            t.hinges,
            t.hinge_scale,
            t.corners,
            m.link_m,
            k,
            m.particle_weight_n,
            self._shear_c,
            self._bend_c,
            order,
            plan.pos if full else plan.pos_upper,
            grad,
            data,
            clamp,
        )
        return parts, grad, data[: plan.nnz], clamp[: plan.nnz]

    def _whole(self, x: np.ndarray, order: int):
        """The compiled Eq. 2 over the whole ply (fixed-only terms included)."""
        m = self.model
        t = m._all
        grad = np.empty(3 * m.n) if order >= 1 else _EMPTY
        parts = _kernel.evaluate(
            np.ascontiguousarray(x, dtype=float).reshape(-1, 3),
            t.links,
            t.hinges,
            t.hinge_scale,
            t.corners,
            m.link_m,
            m.material.spring_k_n_m,
            m.particle_weight_n,
            self._shear_c,
            self._bend_c,
            min(order, 1),
            _EMPTY_POS,
            grad,
            _EMPTY,
            _EMPTY,
        )
        return parts, grad

    def _breakdown(self, x: np.ndarray) -> EnergyBreakdown:
        return EnergyBreakdown(*self._whole(x, 0)[0])

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """Gradient of Eq. 2 (N) at positions ``(rows, cols, 3)``, as :meth:`PlyModel.gradient`.

        Compiled: about ten times faster than the model's vectorised reference.
        """
        x = self.model._flat(x)
        return self._whole(x, 1)[1].reshape(*self.model.shape, 3)

    def _energy0(self, plan: _MaskPlan, x: np.ndarray) -> float:
        e = sum(self._kern(plan, x, 0)[0])
        if self.options.contact is not None:
            e += self._contact(plan, x, 0)[0]
        return e

    def _evaluate1(self, plan: _MaskPlan, x: np.ndarray) -> tuple[float, np.ndarray]:
        """Energy and free gradient ``(3 nf,)`` only (for a convergence check)."""
        parts, g, _, _ = self._kern(plan, x, 1)
        e = sum(parts)
        gf = g[plan.free_dofs]
        if self.options.contact is not None:
            ec, gc, _ = self._contact(plan, x, 1)
            e, gf = e + ec, gf + gc
        return e, gf

    def _evaluate2(self, plan: _MaskPlan, x: np.ndarray, full: bool = False):
        """Energy, free gradient ``(3 nf,)``, exact Hessian CSR data, spring-clamp CSR data.

        Only the entries the factorisation reads, unless ``full`` (see :meth:`_kern`).
        """
        parts, g, data, clamp = self._kern(plan, x, 2, full=full)
        e = sum(parts)
        gf = g[plan.free_dofs]
        if self.options.contact is not None:
            ec, gc, hc = self._contact(plan, x, 2)
            e += ec
            gf = gf + gc
            np.add.at(data, plan.diag_block_pos, hc.ravel())
        return e, gf, data, clamp

    def _clamped(self, plan: _MaskPlan, data: np.ndarray, clamp: np.ndarray) -> np.ndarray:
        """Hessian data with the compressed springs' negative transverse stiffness removed."""
        return data + clamp

    def _csr(self, plan: _MaskPlan, data: np.ndarray) -> sp.csc_matrix:
        ndof = 3 * plan.nf
        # The pattern is symmetric, so the CSR arrays read as CSC are the same matrix.
        return sp.csc_matrix((data, plan.indices, plan.indptr), shape=(ndof, ndof))

    def _newton_direction(self, plan: _MaskPlan, data, clamp, g, state: dict):
        """Newton direction from the first positive-definite matrix of a sequence.

        The exact Hessian (when the last step was a full one), then the Hessian with
        compressed springs clamped, then that plus a growing multiple of the identity.
        """
        if state["exact"]:
            fac = plan.factor(data)
            if fac is not None:
                return fac.solve(-g), fac
            state["exact"] = False
        base = self._clamped(plan, data, clamp)
        fac = plan.factor(base)
        if fac is not None:
            return fac.solve(-g), fac
        scale = float(np.abs(base[plan.diag_pos]).mean()) or 1.0
        tau = max(0.1 * state["tau"], 1e-4 * scale)
        for _ in range(40):
            fac = plan.factor(base, tau)
            if fac is not None:
                state["tau"] = tau
                return fac.solve(-g), fac
            tau *= 8.0
        return -g / scale, None

    def objective(self, fixed: np.ndarray, targets: np.ndarray) -> FreeObjective:
        """Eq. 2 as a function of the free DOFs only, for other optimisers and benchmarks.

        Args:
            fixed: Mask of fixed particles, shape ``(rows, cols)``.
            targets: Positions with the fixed particles' prescribed values, ``(rows, cols, 3)``.

        Returns:
            The objective, starting at the cold-start guess.
        """
        fixed_f, targets_f = self._check(fixed, targets)
        plan = self._plan(fixed_f)
        x = self._cold(plan, targets_f)
        return FreeObjective(self, plan, x)

    # -- the solve ------------------------------------------------------------------------------

    def solve(
        self,
        fixed: np.ndarray,
        targets: np.ndarray,
        *,
        warm: np.ndarray | SolveResult | None = None,
        max_iter: int | None = None,
    ) -> SolveResult:
        """Find the equilibrium of the free particles.

        Args:
            fixed: Mask of fixed particles, shape ``(rows, cols)``: conformed particles and the
                particles of held grasp points.
            targets: Positions ``(rows, cols, 3)`` in the mold frame whose entries at fixed
                particles are their prescribed positions (other entries are ignored).
            warm: A previous state ``(rows, cols, 3)`` (or its result) to start from; the move
                of the fixed particles since then is spread smoothly over the free ones. A cold
                start uses :meth:`initial_guess`.
            max_iter: Overrides ``options.max_iter``.

        Returns:
            The result; ``converged`` is False when the tolerance was not met.

        Raises:
            JobError: On inconsistent shapes, no fixed particle or non-finite input.
        """
        with single_threaded_blas():
            return self._solve(fixed, targets, warm, max_iter)

    def _strained(self, plan: _MaskPlan, x: np.ndarray) -> bool:
        """Whether a start guess is far from equilibrium and worth a continuation.

        That is, whether it stores more spring energy than lifting the whole ply by its own
        size would take (a guess squeezed onto its fixed particles; not one hung from a line).
        """
        m = self.model
        spring = self._kern(plan, x, 0, spring_scale=1.0)[0][0]
        weight = m.particle_weight_n * m.n
        return spring > weight * max(m.rows, m.cols) * m.link_m

    def _newton(self, plan: _MaskPlan, x: np.ndarray, limit: int, gtol: float, max_step, state):
        """Newton iterations from ``x`` until the force tolerance or ``limit`` steps.

        Returns ``(x, steps, converged, message, max force, gradient, last factor)``.
        """
        it, converged, message = 0, False, ""
        e, g, data, clamp = self._evaluate2(plan, x)
        lu = None
        used_exact = False  # whether the last step's matrix was the exact Hessian (so PD)
        while True:
            gnorm = float(np.abs(g).max())
            stationary = gnorm <= gtol
            if stationary:
                # Not a minimum unless the exact Hessian is positive definite: a saddle can be
                # stationary too (a ply stood up on a held edge, which symmetry keeps there).
                saddle = not used_exact and plan.factor(data) is None
            elif it >= limit:
                message = f"not converged after {it} Newton steps (max force {gnorm:.3g} N)"
                break
            else:
                p, lu = self._newton_direction(plan, data, clamp, g, state)
                used_exact = state["exact"]
                step_len = float(np.sqrt((p.reshape(-1, 3) ** 2).sum(axis=1)).max())
                # The exact Hessian is indefinite and the modified step all but vanishes: a
                # saddle, which the modified step approaches and only leaves at an
                # exponentially slow drift (dozens of steps).
                saddle = not used_exact and step_len < _SADDLE_STEP * self.model.link_m
            if saddle:
                # Leave it along the negative curvature instead.
                esc = self._escape(plan, x, e, g, data, max_step)
                if esc is not None:
                    x, e = esc
                    it += 1
                    e, g, data, clamp = self._evaluate2(plan, x)
                    state["exact"] = True
                    continue
            if stationary:
                converged, message = True, "force tolerance met"
                break
            if step_len > max_step:
                p *= max_step / step_len
            slope = float(g @ p)
            alpha, accepted = 1.0, False
            slack = 1e-13 * max(abs(e), 1e-9)
            x_trial = x.copy()
            for _ in range(30):
                x_trial[plan.free_idx] = x[plan.free_idx] + alpha * p.reshape(-1, 3)
                e_trial = self._energy0(plan, x_trial)
                if e_trial <= e + 1e-4 * alpha * slope + slack:
                    accepted = True
                    break
                # Minimum of the quadratic through e, slope and e_trial, within [0.1, 0.5].
                denom = 2.0 * (e_trial - e - alpha * slope)
                a_new = -slope * alpha * alpha / denom if denom > 0 else 0.5 * alpha
                alpha = min(max(a_new, 0.1 * alpha), 0.5 * alpha)
            it += 1
            if not accepted:
                # Close to the minimum the energy decrease of a step can fall below the
                # rounding error of the energy itself; then judge the full step by the force.
                x_trial[plan.free_idx] = x[plan.free_idx] + p.reshape(-1, 3)
                e_full, g_full = self._evaluate1(plan, x_trial)
                if float(np.abs(g_full).max()) < 0.5 * gnorm and e_full <= e + 1e-9 * abs(e):
                    accepted, alpha = True, 1.0
            if not accepted:
                message = f"line search failed after {it} Newton steps (max force {gnorm:.3g} N)"
                break
            # A full step means the quadratic model is good: try the exact Hessian next.
            full = alpha == 1.0 and step_len <= max_step
            likely_done = full and state["exact"] and gnorm < 1e3 * gtol
            state["exact"] = full
            x = x_trial
            if likely_done:
                # Near quadratic convergence the next gradient is usually within tolerance:
                # check it before paying for a Hessian.
                e, g = self._evaluate1(plan, x)
                if float(np.abs(g).max()) <= gtol:
                    continue
            e, g, data, clamp = self._evaluate2(plan, x)
        return x, it, converged, message, gnorm, g, lu

    def _escape(self, plan: _MaskPlan, x: np.ndarray, e: float, g: np.ndarray, data, max_step):
        """A step from near a saddle along a direction of negative curvature of the energy.

        The direction comes from inverse iteration with the exact Hessian shifted until it
        factorises (the shift then sits just above minus its lowest eigenvalue, so that
        eigenvalue's vector dominates after a few solves); the curvature along it is checked
        with a directional difference of the gradient. The step length is found by halving
        from ``max_step`` until the energy falls. Returns ``(x, energy)`` or None when no
        negative curvature or no decrease was found.
        """
        scale = float(np.abs(data[plan.diag_pos]).mean()) or 1.0
        tau, fac = 1e-6 * scale, None
        for _ in range(40):
            fac = plan.factor(data, tau)
            if fac is not None:
                break
            tau *= 4.0
        if fac is None:
            return None
        v = np.random.default_rng(0).standard_normal(3 * plan.nf)  # fixed: reproducible
        for _ in range(4):
            v = fac.solve(v)
            v /= np.linalg.norm(v)
        eps = 1e-6 * self.model.link_m
        xe = x.copy()
        xe[plan.free_idx] += eps * v.reshape(-1, 3)
        gv = self._kern(plan, xe, 1)[1][plan.free_dofs]
        if self.options.contact is not None:
            gv = gv + self._contact(plan, xe, 1)[1]
        if float(v @ (gv - g)) / eps >= 0.0:
            return None
        if float(g @ v) > 0.0:
            v = -v
        d = v.reshape(-1, 3)
        alpha = max_step / float(np.sqrt((d**2).sum(axis=1)).max())
        x_trial = x.copy()
        for _ in range(20):
            x_trial[plan.free_idx] = x[plan.free_idx] + alpha * d
            e_trial = self._energy0(plan, x_trial)
            if e_trial < e:
                return x_trial, e_trial
            alpha *= 0.5
        return None

    def _solve(self, fixed, targets, warm, max_iter) -> SolveResult:
        t0 = time.perf_counter()
        fixed_f, targets_f = self._check(fixed, targets)
        plan = self._plan(fixed_f)
        if warm is not None:
            prev, pred, solved = warm, None, False
            if isinstance(warm, SolveResult):
                prev = warm.positions
                if np.array_equal(warm.fixed.reshape(-1), fixed_f):
                    pred = warm.predictor
                    # A solution on this mask that lost its factor (sent from another
                    # process): the predictor is rebuilt from the state.
                    solved = warm.converged
            x = self._warm(plan, targets_f, prev, pred, solved)
            start = "warm"
        else:
            x = self._cold(plan, targets_f)
            start = "cold"
        opts = self.options
        limit = opts.max_iter if max_iter is None else int(max_iter)
        gtol = opts.gtol_rel * self.model.particle_weight_n
        max_step = opts.max_step_links * self.model.link_m
        it, converged, message, gnorm = 0, False, "", 0.0
        predictor = None
        if plan.nf == 0:
            converged, message = True, "every particle is fixed"
        else:
            if start == "cold" and opts.cold_spring_scale < 1.0 and self._strained(plan, x):
                # Continuation: settle the ply with soft springs first. The soft ply sags and
                # swings into shape in fewer Newton steps (the stiff springs no longer make
                # every large move a curved valley); the stiff solve then starts close by.
                self._k_scale = opts.cold_spring_scale
                try:
                    soft_tol = opts.cold_gtol_rel * self.model.particle_weight_n
                    x, it, _, _, _, _, _ = self._newton(
                        plan, x, limit, max(soft_tol, gtol), max_step, {"exact": False, "tau": 0.0}
                    )
                finally:
                    self._k_scale = 1.0
            state = {"exact": start == "warm", "tau": 0.0}
            x, it2, converged, message, gnorm, g, lu = self._newton(
                plan, x, limit - it, gtol, max_step, state
            )
            it += it2
            if not converged and it >= limit:
                message = f"not converged after {it} Newton steps (max force {gnorm:.3g} N)"
            if converged and lu is not None:
                predictor = lu
        pos = x.reshape(*self.model.shape, 3)
        bd = self._breakdown(x)
        if opts.contact is not None and plan.nf:
            bd = EnergyBreakdown(
                bd.spring_j, bd.shear_j, bd.bending_j, bd.gravity_j, self._contact(plan, x, 0)[0]
            )
        return SolveResult(
            positions=pos,
            fixed=fixed_f.reshape(self.model.shape).copy(),
            converged=converged,
            iterations=it,
            energy_j=bd.total_j,
            grad_norm_n=gnorm,
            time_s=time.perf_counter() - t0,
            breakdown=bd,
            start=start,
            message=message,
            n_free=plan.nf,
            predictor=predictor,
        )


def _affine_map(duv: np.ndarray, dp: np.ndarray, link_m: float, bulk: np.ndarray) -> np.ndarray:
    """Least-squares linear map ``(3, 2)`` of centred rest coordinates onto centred targets.

    ``duv`` has shape ``(k, 2)``, ``dp`` ``(k, 3)``. When the fixed particles are collinear (or
    single), as when only grippers hold the ply, the map is completed so that the rest of the
    ply (on the side of ``bulk``, the centred rest centroid of all particles) hangs straight
    down from the fixed line: close to the answer, not a horizontal ply that must swing down.
    """
    tol = 1e-9 * link_m
    if len(duv) > 1:
        _, s, vt = np.linalg.svd(duv, full_matrices=False)
    else:
        s, vt = np.zeros(1), np.eye(2)
    if len(s) == 2 and s[1] > tol:
        return np.linalg.lstsq(duv, dp, rcond=None)[0].T
    d = vt[0] if s[0] > tol else np.array([1.0, 0.0])
    proj = duv @ d
    denom = float(proj @ proj)
    a = (dp.T @ proj) / denom if denom > tol**2 else np.array([d[0], d[1], 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.array([d[0], d[1], 0.0])
    n_dir = np.array([-d[1], d[0]])
    ah = a / np.linalg.norm(a)
    down = np.array([0.0, 0.0, -1.0])
    b = down - (down @ ah) * ah
    if np.linalg.norm(b) < 1e-6:  # the fixed line is vertical: lay the rest out horizontally
        b = np.cross([0.0, 0.0, 1.0], ah)
        if np.linalg.norm(b) < 1e-9:
            b = np.array([0.0, 1.0, 0.0])
    b = b / np.linalg.norm(b)
    side = float(bulk @ n_dir)
    if side < 0.0:
        b = -b
    return np.outer(a, d) + np.outer(b, n_dir)
