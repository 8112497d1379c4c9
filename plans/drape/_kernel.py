"""Compiled evaluation of Eq. 2 for the Newton solver: energy, gradient and Hessian in one pass.

The same model as :meth:`plans.drape.particles.PlyModel._evaluate` (which stays the readable
reference the tests compare against), fused into one loop over the terms that scatters the
gradient and the Hessian blocks straight into the solver's CSR data. The vectorised numpy
version spends most of its time in the overhead of ~100 small array operations per call on a
few hundred terms; here one call costs about what the arithmetic costs.

Block entries are addressed as in the solver's ``_MaskPlan.pos``: for each term (links, then
hinges, then corners) its ``(3 k) x (3 k)`` block in particle-major DOF order, row-major, maps
to a CSR slot, or to the dump slot ``nnz`` (the last) when it touches a fixed DOF.

Arithmetic follows numpy's error model (a zero-length link gives inf or nan, not an
exception), as the reference does: a caller passing a degenerate state, such as two particles
pinched into one by a gripper, sees the same non-finite energy either way. Entries
mapped to the dump slot are skipped, so a caller that needs only the upper triangle of the
(reordered) matrix, as the banded Cholesky does, maps the others there and saves their work.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plans.drape.particles import _COS_LIMIT

# Coefficients of the link vectors (u, v) over a term's three particles, as in particles.py.
_BU_CORNER = np.array([-1.0, 1.0, 0.0])
_BV_CORNER = np.array([-1.0, 0.0, 1.0])
_BU_HINGE = np.array([-1.0, 1.0, 0.0])
_BV_HINGE = np.array([0.0, -1.0, 1.0])


@njit(cache=True, inline="always", error_model="numpy")
def _add(total, comp, value):
    """Neumaier's compensated addition: ``(total, compensation)`` after adding ``value``."""
    t = total + value
    if abs(total) >= abs(value):
        comp += (total - t) + value
    else:
        comp += (value - t) + total
    return t, comp


@njit(cache=True, inline="always", error_model="numpy")
def _shear(c, k, b):
    """Eq. 4 shear energy of a corner in ``c`` with ``k = scale a exp(-b pi / 2)``."""
    c = min(max(c, -_COS_LIMIT), _COS_LIMIT)
    s = math.asin(c)
    one_m = 1.0 - c * c
    root = math.sqrt(one_m)
    ez = math.exp(b * s)
    iz = 1.0 / ez
    ch = 0.5 * (ez + iz)
    sh = 0.5 * (ez - iz)
    e = k * (ch - 1.0)
    d1 = k * b * sh / root
    d2 = k * (b * b * ch / one_m + b * sh * c / (one_m * root))
    return e, d1, d2


@njit(cache=True, inline="always", error_model="numpy")
def _exp_capped(z, cap, e_cap):
    """``exp(z)`` and its two derivatives, continued linearly above ``cap`` (``e_cap = e^cap``)."""
    if z > cap:
        return e_cap * (1.0 + (z - cap)), e_cap, 0.0
    ez = math.exp(z)
    return ez, ez, ez


@njit(cache=True, inline="always", error_model="numpy")
def _bend(c, q):
    """Smoothed Eq. 5 bending energy of a hinge in ``c``; ``q`` from :func:`bend_constants`."""
    rho2, delta, a1, b1, a2, b2, cap1, cap2, ecap1, ecap2, offset = (
        q[0],
        q[1],
        q[2],
        q[3],
        q[4],
        q[5],
        q[6],
        q[7],
        q[8],
        q[9],
        q[10],
    )
    c = min(max(c, -_COS_LIMIT), 1.0)
    inv = 1.0 / (1.0 + c)
    qq = rho2 * 4.0 * (1.0 - c) * inv
    dq = rho2 * -8.0 * inv * inv
    ddq = rho2 * 16.0 * inv * inv * inv
    r2 = qq + delta * delta
    r = math.sqrt(r2)
    phi = r - delta
    dphi = 0.5 / r
    ddphi = -0.25 / (r2 * r)
    v1, s1, c1 = _exp_capped(b1 * (phi - math.pi), cap1, ecap1)
    v2, s2, c2 = _exp_capped(b2 * (phi - math.pi), cap2, ecap2)
    f = a1 * v1 + a2 * v2 - offset
    df = a1 * b1 * s1 + a2 * b2 * s2
    ddf = a1 * b1 * b1 * c1 + a2 * b2 * b2 * c2
    d1 = df * dphi * dq
    d2 = ddf * (dphi * dq) ** 2 + df * (ddphi * dq * dq + dphi * ddq)
    return f, d1, d2


def shear_constants(scale: float, a: float, b: float) -> np.ndarray:
    """What :func:`_shear` takes: ``(scale a exp(-b pi / 2), b)``."""
    return np.array([scale * a * math.exp(-b * math.pi / 2.0), b])


def bend_constants(rho, delta, a1, b1, a2, b2, phi_max) -> np.ndarray:
    """What :func:`_bend` takes, with the exponentials that do not depend on ``c`` evaluated."""
    cap1, cap2 = b1 * (phi_max - math.pi), b2 * (phi_max - math.pi)
    offset = a1 * math.exp(-b1 * math.pi) + a2 * math.exp(-b2 * math.pi)
    return np.array(
        [rho * rho, delta, a1, b1, a2, b2, cap1, cap2, math.exp(cap1), math.exp(cap2), offset]
    )


@njit(cache=True, inline="always", error_model="numpy")
def _angle_term(x, p0, p1, p2, bu, bv, e_of_c, params, w, order, grad, pos, base, data, a):
    """One three-particle term: add its gradient and Hessian; return its energy.

    ``e_of_c`` is 0 for shear, 1 for bending; ``w`` multiplies the energy; ``a`` is scratch
    space ``(3, 3, 3)`` for the Hessian blocks in the link vectors (uu, vv, uv).
    """
    u0 = bu[0] * x[p0, 0] + bu[1] * x[p1, 0] + bu[2] * x[p2, 0]
    u1 = bu[0] * x[p0, 1] + bu[1] * x[p1, 1] + bu[2] * x[p2, 1]
    u2 = bu[0] * x[p0, 2] + bu[1] * x[p1, 2] + bu[2] * x[p2, 2]
    v0 = bv[0] * x[p0, 0] + bv[1] * x[p1, 0] + bv[2] * x[p2, 0]
    v1 = bv[0] * x[p0, 1] + bv[1] * x[p1, 1] + bv[2] * x[p2, 1]
    v2 = bv[0] * x[p0, 2] + bv[1] * x[p1, 2] + bv[2] * x[p2, 2]
    iu = 1.0 / math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    iv = 1.0 / math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    uh = (u0 * iu, u1 * iu, u2 * iu)
    vh = (v0 * iv, v1 * iv, v2 * iv)
    c = uh[0] * vh[0] + uh[1] * vh[1] + uh[2] * vh[2]
    if e_of_c == 0:
        e, d1, d2 = _shear(c, params[0], params[1])
    else:
        e, d1, d2 = _bend(c, params)
    e *= w
    if order == 0:
        return e
    d1 *= w
    d2 *= w
    gu = ((vh[0] - c * uh[0]) * iu, (vh[1] - c * uh[1]) * iu, (vh[2] - c * uh[2]) * iu)
    gv = ((uh[0] - c * vh[0]) * iv, (uh[1] - c * vh[1]) * iv, (uh[2] - c * vh[2]) * iv)
    ps = (p0, p1, p2)
    for m in range(3):
        pm = 3 * ps[m]
        for i in range(3):
            grad[pm + i] += d1 * (bu[m] * gu[i] + bv[m] * gv[i])
    if order < 2:
        return e
    dump = data.shape[0] - 1
    s_u = d1 * iu
    s_v = d1 * iv
    k_u = d1 * c * iu * iu
    k_v = d1 * c * iv * iv
    r = d1 * iu * iv
    for i in range(3):
        for j in range(3):
            a[0, i, j] = gu[i] * (d2 * gu[j] - s_u * uh[j]) + uh[i] * (k_u * uh[j] - s_u * gu[j])
            a[1, i, j] = gv[i] * (d2 * gv[j] - s_v * vh[j]) + vh[i] * (k_v * vh[j] - s_v * gv[j])
            a[2, i, j] = gu[i] * d2 * gv[j] - uh[i] * s_u * gv[j] - vh[i] * r * vh[j]
        a[0, i, i] -= k_u
        a[1, i, i] -= k_v
        a[2, i, i] += r
    for m in range(3):
        for n in range(3):
            cuu = bu[m] * bu[n]
            cuv = bu[m] * bv[n]
            cvu = bv[m] * bu[n]
            cvv = bv[m] * bv[n]
            for i in range(3):
                row = base + (3 * m + i) * 9 + 3 * n
                for j in range(3):
                    slot = pos[row + j]
                    if slot == dump:  # a fixed DOF, or an entry the caller does not want
                        continue
                    val = cuu * a[0, i, j] + cuv * a[2, i, j] + cvu * a[2, j, i] + cvv * a[1, i, j]
                    data[slot] += val
    return e


@njit(cache=True, error_model="numpy")
def evaluate(
    x,
    links,
    hinges,
    hinge_scale,
    corners,
    link_m,
    spring_k,
    weight_n,
    shear_params,
    bend_params,
    order,
    pos,
    grad,
    data,
    clamp,
):
    """Energy parts of Eq. 2 and, by ``order``, the gradient and the Hessian's CSR data.

    Args:
        x: Positions ``(n, 3)``.
        links: Particle pairs of the springs ``(m, 2)``.
        hinges: Particle triples of the hinges ``(h, 3)``, the middle one the hinge.
        hinge_scale: Bending energy multiplier per hinge ``(h,)``.
        corners: Particle triples of the shear corners ``(t, 3)``, the first one the corner.
        link_m: Rest length of a link, m.
        spring_k: Spring constant, N/m (energy ``k dx**2``).
        weight_n: Weight of one particle, N.
        shear_params: :func:`shear_constants` of the shear fit.
        bend_params: :func:`bend_constants` of the bending surrogate.
        order: 0 energy only, 1 and the gradient, 2 and the Hessian.
        pos: CSR slot of every block entry (see the module docstring).
        grad: Output ``(3 n,)``, zeroed here when ``order >= 1``.
        data: Output ``(nnz + 1,)``: the exact Hessian; zeroed here when ``order >= 2``.
        clamp: Output ``(nnz + 1,)``: what clamping compressed springs adds; zeroed likewise.

    Returns:
        ``(spring, shear, bending, gravity)`` energies, J.
    """
    n = x.shape[0]
    if order >= 1:
        grad[:] = 0.0
    dump = data.shape[0] - 1
    if order >= 2:
        data[:] = 0.0
        clamp[:] = 0.0
    # Energies are summed with Neumaier's compensation: near a minimum the line search
    # compares energies that differ by less than a naive sum's rounding error.
    e_spring, c_spring = 0.0, 0.0
    e_grav, c_grav = 0.0, 0.0
    for a in range(n):
        e_grav, c_grav = _add(e_grav, c_grav, x[a, 2])
    e_grav = (e_grav + c_grav) * weight_n
    d = np.empty(3)
    h = np.empty((3, 3))
    f = np.empty((3, 3))
    scratch = np.empty((3, 3, 3))
    base = 0
    for t in range(links.shape[0]):
        i0, i1 = links[t, 0], links[t, 1]
        for i in range(3):
            d[i] = x[i1, i] - x[i0, i]
        ell = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        stretch = ell - link_m
        e_spring, c_spring = _add(e_spring, c_spring, spring_k * stretch * stretch)
        if order >= 1:
            gs = 2.0 * spring_k * stretch / ell
            for i in range(3):
                grad[3 * i0 + i] -= gs * d[i]
                grad[3 * i1 + i] += gs * d[i]
        if order >= 2:
            trans = 1.0 - link_m / ell
            neg = max(-trans, 0.0)
            inv2 = 1.0 / (ell * ell)
            for i in range(3):
                for j in range(3):
                    dd = d[i] * d[j] * inv2
                    eye = 1.0 if i == j else 0.0
                    h[i, j] = 2.0 * spring_k * (dd + trans * (eye - dd))
                    f[i, j] = 2.0 * spring_k * neg * (eye - dd)
            for m in range(2):
                for nn in range(2):
                    sgn = 1.0 if m == nn else -1.0
                    for i in range(3):
                        row = base + (3 * m + i) * 6 + 3 * nn
                        for j in range(3):
                            slot = pos[row + j]
                            if slot == dump:
                                continue
                            data[slot] += sgn * h[i, j]
                            clamp[slot] += sgn * f[i, j]
        base += 36
    e_bend, c_bend = 0.0, 0.0
    for t in range(hinges.shape[0]):
        e = _angle_term(
            x,
            hinges[t, 0],
            hinges[t, 1],
            hinges[t, 2],
            _BU_HINGE,
            _BV_HINGE,
            1,
            bend_params,
            hinge_scale[t],
            order,
            grad,
            pos,
            base,
            data,
            scratch,
        )
        e_bend, c_bend = _add(e_bend, c_bend, e)
        base += 81
    e_shear, c_shear = 0.0, 0.0
    for t in range(corners.shape[0]):
        e = _angle_term(
            x,
            corners[t, 0],
            corners[t, 1],
            corners[t, 2],
            _BU_CORNER,
            _BV_CORNER,
            0,
            shear_params,
            1.0,
            order,
            grad,
            pos,
            base,
            data,
            scratch,
        )
        e_shear, c_shear = _add(e_shear, c_shear, e)
        base += 81
    if order >= 1:
        for a in range(n):
            grad[3 * a + 2] += weight_n
    return e_spring + c_spring, e_shear + c_shear, e_bend + c_bend, e_grav


@njit(cache=True)
def _rank(nbr, row, count, b):
    """Position of particle ``b`` among the sorted neighbours ``nbr[row, :count]``."""
    for k in range(count):
        if nbr[row, k] == b:
            return k
    return -1


@njit(cache=True)
def hessian_pattern(reds, nf):
    """CSR pattern of the free-free Hessian and each term block entry's slot in its data.

    Args:
        reds: Per term type (links, hinges, corners), its particles as free indices
            ``(terms, k)``, -1 for a fixed particle.
        nf: Number of free particles.

    Returns:
        ``(indptr, indices, pos, diag_block_pos, pindptr, pindices)``: the CSR arrays over the
        ``3 nf`` free DOFs (every pair of particles sharing a term is a dense 3x3 block; rows,
        and columns within a row, ascending), the slot of every entry of every term block (in
        order of ``reds``, each ``(3 k) x (3 k)`` in particle-major DOF order, row-major;
        ``nnz`` when it touches a fixed DOF), the slots of each free particle's diagonal 3x3
        block, and the particle graph's CSR arrays.
    """
    cap = 32  # a grid particle shares terms with itself and 12 others
    nbr = np.full((nf, cap), -1, np.int64)
    deg = np.zeros(nf, np.int64)
    for red in reds:
        for t in range(red.shape[0]):
            for m in range(red.shape[1]):
                a = red[t, m]
                if a < 0:
                    continue
                for n in range(red.shape[1]):
                    b = red[t, n]
                    if b < 0 or _rank(nbr, a, deg[a], b) >= 0:
                        continue
                    if deg[a] == cap:
                        raise ValueError("a particle shares terms with too many others")
                    # insert b keeping the row sorted
                    k = deg[a]
                    while k > 0 and nbr[a, k - 1] > b:
                        nbr[a, k] = nbr[a, k - 1]
                        k -= 1
                    nbr[a, k] = b
                    deg[a] += 1
    pindptr = np.zeros(nf + 1, np.int32)
    for a in range(nf):
        pindptr[a + 1] = pindptr[a] + deg[a]
    pindices = np.empty(pindptr[nf], np.int32)
    for a in range(nf):
        for k in range(deg[a]):
            pindices[pindptr[a] + k] = nbr[a, k]
    indptr = np.zeros(3 * nf + 1, np.int32)
    for a in range(nf):
        for i in range(3):
            indptr[3 * a + i + 1] = indptr[3 * a + i] + 3 * deg[a]
    nnz = indptr[3 * nf]
    indices = np.empty(nnz, np.int32)
    diag = np.empty(9 * nf, np.int64)
    for a in range(nf):
        for k in range(deg[a]):
            b = nbr[a, k]
            for i in range(3):
                for j in range(3):
                    slot = indptr[3 * a + i] + 3 * k + j
                    indices[slot] = 3 * b + j
                    if b == a:
                        diag[9 * a + 3 * i + j] = slot
    total = 0
    for red in reds:
        total += red.shape[0] * 9 * red.shape[1] * red.shape[1]
    pos = np.empty(total, np.int32)
    o = 0
    for red in reds:
        kk = red.shape[1]
        for t in range(red.shape[0]):
            for m in range(kk):
                a = red[t, m]
                for i in range(3):
                    for n in range(kk):
                        b = red[t, n]
                        k = -1 if a < 0 or b < 0 else _rank(nbr, a, deg[a], b)
                        for j in range(3):
                            pos[o] = nnz if k < 0 else indptr[3 * a + i] + 3 * k + j
                            o += 1
    return indptr, indices, pos, diag, pindptr, pindices


def warm_up() -> None:
    """Load (or compile, the first time on a machine) the kernel now, not on the first solve.

    Called before forking solver workers, so that each of them inherits the machine code
    instead of loading it again.
    """
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    tri = np.array([[0, 1, 2]])
    hessian_pattern((np.array([[0, 1]]), tri, np.array([[-1, 1, 2]])), 3)
    pos = np.zeros(36 + 81 + 81, dtype=np.int32)
    out = np.zeros(9)
    evaluate(
        x,
        np.array([[0, 1]]),
        tri,
        np.ones(1),
        tri,
        1.0,
        1.0,
        1.0,
        shear_constants(1.0, 1.0, 1.0),
        bend_constants(1.0, 0.1, 1.0, 1.0, 1.0, 1.0, 1.6),
        2,
        pos,
        out,
        np.zeros(1),
        np.zeros(1),
    )
