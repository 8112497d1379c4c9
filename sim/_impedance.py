"""Compiled Cartesian impedance law of the emulated arms (one call per physics step).

The same law as :func:`sim.arm.impedance_law` (the readable numpy reference the tests compare
against), written as loops over 6- and 7-vectors: numpy spends most of its time on the
overhead of ~35 small array operations per step, here the call costs what the arithmetic costs.

The kernels write into arrays they are given (the ``_into`` forms) and take their temporaries
from one scratch vector, so a physics step allocates nothing (it allocated ~40 small arrays).
:func:`arm_terms` and :func:`impedance_torques` are allocating wrappers around the same kernels.
The per-step entry point :func:`control_torques` takes the arm's constant model and gains
packed into one vector (:func:`pack_params`): dispatching a compiled call costs about 0.15 us
per array argument, and the step had fifteen.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.lib.stride_tricks import as_strided

#: Joints of the emulated arms. The kernels are compiled for this many: with the sizes known
#: the compiler unrolls the short loops (about 1 us of the 5 us step).
N_JOINTS = 7


@njit(cache=True, inline="always")
def _view2(buf, o, a, b):
    """``buf[o : o + a b]`` as an (a, b) C-ordered array, without copying.

    Unlike ``reshape`` (an opaque runtime call) the shape and strides stay visible to the
    compiler: with ``reshape`` views the step ran slower than with fresh arrays. Nothing
    checks that ``buf`` is long enough: the callers size their scratch by the ``*_size``
    functions below.
    """
    return as_strided(buf[o : o + a * b], (a, b), (8 * b, 8))


@njit(cache=True, inline="always")
def _view3(buf, o, a, b, c):
    """``buf[o : o + a b c]`` as an (a, b, c) C-ordered array (no copy)."""
    return as_strided(buf[o : o + a * b * c], (a, b, c), (8 * b * c, 8 * c, 8))


@njit(cache=True)
def arm_terms_work_size(n: int) -> int:
    """Scratch floats :func:`_arm_terms_into` needs for an ``n``-joint arm."""
    return 3 * n * n + 33 * n + 33


@njit(cache=True)
def impedance_work_size(n: int) -> int:
    """Scratch floats :func:`_impedance_into` needs for an ``n``-joint arm."""
    return 4 * n * n + 15 * n + 93


@njit(cache=True)
def params_size(n: int) -> int:
    """Length of the packed model and gains of an ``n``-joint arm (:func:`pack_params`)."""
    return 30 * n + 36


@njit(cache=True)
def control_work_size(n: int) -> int:
    """Scratch floats :func:`control_torques` needs for an ``n``-joint arm."""
    return n * n + 7 * n + 16 + arm_terms_work_size(n) + impedance_work_size(n)


@njit(cache=True)
def _cholesky_solve_into(A, B, L, X):
    """``X = A^-1 B`` for a symmetric positive definite ``A`` (lower triangle read).

    ``A`` and the scratch ``L`` for its factor are (n, n), ``B`` and ``X`` (n, m).
    """
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    m = B.shape[1]
    for c in range(m):
        for i in range(n):
            s = B[i, c]
            for k in range(i):
                s -= L[i, k] * X[k, c]
            X[i, c] = s / L[i, i]
        for i in range(n - 1, -1, -1):
            s = X[i, c]
            for k in range(i + 1, n):
                s -= L[k, i] * X[k, c]
            X[i, c] = s / L[i, i]


@njit(cache=True)
def _impedance_into(
    q, qd, T, J, M_upper, T_d, q_null, stiffness, damping6, force_ff, bias, tau_max,
    dt, rot_stiffness, null_stiffness, null_damping, jjt_reg, work, tau,
):  # fmt: skip
    """:func:`impedance_torques` into ``tau`` (n,), ``n`` = :data:`N_JOINTS`.

    Temporaries live in ``work`` (:func:`impedance_work_size` floats).
    """
    n = N_JOINTS
    e = work[0:3]
    f_tool = work[3:6]
    wrench = work[6:12]
    E = _view2(work, 12, 3, 3)
    A = _view2(work, 21, 6, 6)
    L6 = _view2(work, 57, 6, 6)
    o = 93
    X = _view2(work, o, 6, n)
    o += 6 * n
    null = _view2(work, o, n, n)
    o += n * n
    Jt = _view2(work, o, 6, n)
    o += 6 * n
    D = _view2(work, o, n, n)
    o += n * n
    B = _view2(work, o, n, n)
    o += n * n
    Ln = _view2(work, o, n, n)
    o += n * n
    rhs = _view2(work, o, n, 1)
    o += n
    qd_next = _view2(work, o, n, 1)
    o += n
    posture = work[o : o + n]
    # Springs along the desired tool axes, and the commanded force.
    for i in range(3):
        e[i] = T_d[i, 3] - T[i, 3]
    for j in range(3):
        s = 0.0
        for i in range(3):
            s += T_d[i, j] * e[i]
        f_tool[j] = stiffness[j] * s + force_ff[j]
    for i in range(3):
        wrench[i] = T_d[i, 0] * f_tool[0] + T_d[i, 1] * f_tool[1] + T_d[i, 2] * f_tool[2]
    # Orientation error: the skew part of E = R_d R^T.
    for i in range(3):
        for j in range(3):
            E[i, j] = T_d[i, 0] * T[j, 0] + T_d[i, 1] * T[j, 1] + T_d[i, 2] * T[j, 2]
    h = 0.5 * rot_stiffness
    wrench[3] = h * (E[2, 1] - E[1, 2])
    wrench[4] = h * (E[0, 2] - E[2, 0])
    wrench[5] = h * (E[1, 0] - E[0, 1])
    # Nullspace projector I - J^T (J J^T + reg)^-1 J.
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(n):
                s += J[i, k] * J[j, k]
            A[i, j] = s
        A[i, i] += jjt_reg
    _cholesky_solve_into(A, J, L6, X)
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(6):
                s += J[k, i] * X[k, j]
            null[i, j] = (1.0 if i == j else 0.0) - s
    # Joint-space damping D = Jt^T diag(d) Jt + d_null N, Jt the Jacobian in tool axes.
    for k in range(n):
        for i in range(3):
            Jt[i, k] = T_d[0, i] * J[0, k] + T_d[1, i] * J[1, k] + T_d[2, i] * J[2, k]
        for i in range(3, 6):
            Jt[i, k] = J[i, k]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(6):
                s += Jt[k, i] * damping6[k] * Jt[k, j]
            D[i, j] = s + null_damping * null[i, j]
    # Implicit damping: the speed the next step will have, (M + dt D)^-1 M qd.
    for i in range(n):
        s = 0.0
        for j in range(n):
            m = M_upper[i, j] if i <= j else M_upper[j, i]
            B[i, j] = m + dt * D[i, j]
            s += m * qd[j]
        rhs[i, 0] = s
    _cholesky_solve_into(B, rhs, Ln, qd_next)
    for j in range(n):
        posture[j] = null_stiffness * (q_null[j] - q[j])
    for i in range(n):
        s = bias[i]
        for k in range(6):
            s += J[k, i] * wrench[k]
        for j in range(n):
            s += null[i, j] * posture[j] - D[i, j] * qd_next[j, 0]
        tau[i] = min(max(s, -tau_max[i]), tau_max[i])


@njit(cache=True)
def impedance_torques(
    q: np.ndarray,
    qd: np.ndarray,
    T: np.ndarray,
    J: np.ndarray,
    M_upper: np.ndarray,
    T_d: np.ndarray,
    q_null: np.ndarray,
    stiffness: np.ndarray,
    damping6: np.ndarray,
    force_ff: np.ndarray,
    bias: np.ndarray,
    tau_max: np.ndarray,
    dt: float,
    rot_stiffness: float,
    null_stiffness: float,
    null_damping: float,
    jjt_reg: float,
) -> np.ndarray:
    """Joint torques of the impedance law (see :func:`sim.arm.impedance_law`), N m, (7,).

    Args:
        q: Joint positions, rad, (7,).
        qd: Joint speeds, rad/s, (7,).
        T: TCP pose, base frame, (4, 4).
        J: TCP Jacobian, base frame, rows v then omega, (6, 7).
        M_upper: Joint-space mass matrix; only its upper triangle is read, (7, 7).
        T_d: Desired TCP pose, base frame, (4, 4).
        q_null: Posture the nullspace spring pulls towards, (7,).
        stiffness: Translational stiffness along the desired tool axes, N/m, (3,).
        damping6: Damping along the tool axes (N s/m) and about the rotation axes
            (N m s/rad), (6,).
        force_ff: Commanded force along the desired tool axes, N, (3,).
        bias: Gravity and Coriolis torques, N m, (7,).
        tau_max: Torque bounds, N m, (7,).
        dt: Physics time step, s.
        rot_stiffness: Rotational stiffness, N m/rad.
        null_stiffness: Nullspace posture stiffness, N m/rad.
        null_damping: Nullspace damping, N m s/rad.
        jjt_reg: Regularisation added to the diagonal of J J^T.
    """
    n = N_JOINTS
    if q.shape[0] != n or J.shape != (6, n) or M_upper.shape != (n, n):
        raise ValueError("the impedance kernel is compiled for N_JOINTS joints")
    tau = np.empty(n)
    _impedance_into(
        q, qd, T, J, M_upper, T_d, q_null, stiffness, damping6, force_ff, bias, tau_max,
        dt, rot_stiffness, null_stiffness, null_damping, jjt_reg,
        np.empty(impedance_work_size(n)), tau,
    )  # fmt: skip
    return tau


@njit(cache=True, inline="always")
def _add_rigid_accel(a, al, w, r0, r1, r2):
    """``a += al x r + w x (w x r)``: a point ``r`` further along a rigid body, in place."""
    wr0 = w[1] * r2 - w[2] * r1
    wr1 = w[2] * r0 - w[0] * r2
    wr2 = w[0] * r1 - w[1] * r0
    a[0] += al[1] * r2 - al[2] * r1 + w[1] * wr2 - w[2] * wr1
    a[1] += al[2] * r0 - al[0] * r2 + w[2] * wr0 - w[0] * wr2
    a[2] += al[0] * r1 - al[1] * r0 + w[0] * wr1 - w[1] * wr0


@njit(cache=True)
def _arm_terms_into(
    q, qd, placements, mass, com, inertia, T_last_tcp, gravity, T, J, M, bias, work
):  # fmt: skip
    """:func:`arm_terms` into ``T`` (4, 4), ``J`` (6, n), ``M`` (n, n), ``bias`` (n,).

    ``n`` is :data:`N_JOINTS`; temporaries live in ``work`` (:func:`arm_terms_work_size`
    floats).
    """
    n = N_JOINTS
    o = 0
    R = _view3(work, o, n, 3, 3)
    o += 9 * n
    p = _view2(work, o, n, 3)
    o += 3 * n
    c = _view2(work, o, n, 3)
    o += 3 * n
    z = _view2(work, o, n, 3)
    o += 3 * n
    Iw = _view3(work, o, n, 3, 3)
    o += 9 * n
    V = _view3(work, o, n, n, 3)
    o += 3 * n * n
    F = _view2(work, o, n, 3)
    o += 3 * n
    N = _view2(work, o, n, 3)
    o += 3 * n
    Rp = _view2(work, o, 3, 3)
    pp = work[o + 9 : o + 12]
    Iz = work[o + 12 : o + 15]
    w = work[o + 15 : o + 18]
    al = work[o + 18 : o + 21]
    ao = work[o + 21 : o + 24]
    t = work[o + 24 : o + 27]
    f = work[o + 27 : o + 30]
    m = work[o + 30 : o + 33]
    for i in range(3):
        pp[i] = 0.0
        for j in range(3):
            Rp[i, j] = 1.0 if i == j else 0.0
    for k in range(n):
        A = placements[k]
        cq, sq = np.cos(q[k]), np.sin(q[k])
        if k > 0:
            Rp = R[k - 1]
            pp = p[k - 1]
        for i in range(3):
            # Parent rotation times the placement's rotation, then the joint's turn about z.
            r0 = Rp[i, 0] * A[0, 0] + Rp[i, 1] * A[1, 0] + Rp[i, 2] * A[2, 0]
            r1 = Rp[i, 0] * A[0, 1] + Rp[i, 1] * A[1, 1] + Rp[i, 2] * A[2, 1]
            r2 = Rp[i, 0] * A[0, 2] + Rp[i, 1] * A[1, 2] + Rp[i, 2] * A[2, 2]
            p[k, i] = pp[i] + Rp[i, 0] * A[0, 3] + Rp[i, 1] * A[1, 3] + Rp[i, 2] * A[2, 3]
            R[k, i, 0] = r0 * cq + r1 * sq
            R[k, i, 1] = -r0 * sq + r1 * cq
            R[k, i, 2] = r2
        for i in range(3):
            c[k, i] = p[k, i] + R[k, i, 0] * com[k, 0] + R[k, i, 1] * com[k, 1] + (
                R[k, i, 2] * com[k, 2]
            )
    Rn = R[n - 1]
    pn = p[n - 1]
    for i in range(3):
        for j in range(3):
            T[i, j] = Rn[i, 0] * T_last_tcp[0, j] + Rn[i, 1] * T_last_tcp[1, j] + (
                Rn[i, 2] * T_last_tcp[2, j]
            )
        T[i, 3] = pn[i] + Rn[i, 0] * T_last_tcp[0, 3] + Rn[i, 1] * T_last_tcp[1, 3] + (
            Rn[i, 2] * T_last_tcp[2, 3]
        )
    T[3, 0] = 0.0
    T[3, 1] = 0.0
    T[3, 2] = 0.0
    T[3, 3] = 1.0
    # Joint axes (the frames' z) and the TCP's geometric Jacobian.
    for k in range(n):
        for i in range(3):
            z[k, i] = R[k, i, 2]
    for k in range(n):
        d0, d1, d2 = T[0, 3] - p[k, 0], T[1, 3] - p[k, 1], T[2, 3] - p[k, 2]
        J[0, k] = z[k, 1] * d2 - z[k, 2] * d1
        J[1, k] = z[k, 2] * d0 - z[k, 0] * d2
        J[2, k] = z[k, 0] * d1 - z[k, 1] * d0
        J[3, k] = z[k, 0]
        J[4, k] = z[k, 1]
        J[5, k] = z[k, 2]
    # Inertias about the centres in the base frame, R I R^T.
    for k in range(n):
        for i in range(3):
            for j in range(3):
                s = 0.0
                for a in range(3):
                    for b in range(3):
                        s += R[k, i, a] * inertia[k, a, b] * R[k, j, b]
                Iw[k, i, j] = s
    # Mass matrix: sum over links k of m Jv^T Jv + Jw^T I Jw, the Jacobians of k's centre,
    # whose columns i <= k are z_i x (c_k - p_i) and z_i.
    for k in range(n):
        for i in range(k + 1):
            d0, d1, d2 = c[k, 0] - p[i, 0], c[k, 1] - p[i, 1], c[k, 2] - p[i, 2]
            V[k, i, 0] = z[i, 1] * d2 - z[i, 2] * d1
            V[k, i, 1] = z[i, 2] * d0 - z[i, 0] * d2
            V[k, i, 2] = z[i, 0] * d1 - z[i, 1] * d0
    for i in range(n):
        for j in range(n):
            M[i, j] = 0.0
    for k in range(n):
        for i in range(k + 1):
            for a in range(3):
                Iz[a] = Iw[k, a, 0] * z[i, 0] + Iw[k, a, 1] * z[i, 1] + Iw[k, a, 2] * z[i, 2]
            for j in range(i + 1):
                M[i, j] += mass[k] * (
                    V[k, i, 0] * V[k, j, 0] + V[k, i, 1] * V[k, j, 1] + V[k, i, 2] * V[k, j, 2]
                ) + Iz[0] * z[j, 0] + Iz[1] * z[j, 1] + Iz[2] * z[j, 2]
    for i in range(n):
        for j in range(i):
            M[j, i] = M[i, j]
    # Recursive Newton-Euler at zero joint acceleration, gravity as a base acceleration:
    # angular speed w and acceleration al of each link, acceleration ao of its joint origin.
    for i in range(3):
        w[i] = 0.0
        al[i] = 0.0
        ao[i] = -gravity[i]
    for k in range(n):
        if k > 0:
            r0, r1, r2 = p[k, 0] - p[k - 1, 0], p[k, 1] - p[k - 1, 1], p[k, 2] - p[k - 1, 2]
            _add_rigid_accel(ao, al, w, r0, r1, r2)
        z0, z1, z2 = z[k, 0] * qd[k], z[k, 1] * qd[k], z[k, 2] * qd[k]
        al[0] += w[1] * z2 - w[2] * z1
        al[1] += w[2] * z0 - w[0] * z2
        al[2] += w[0] * z1 - w[1] * z0
        w[0] += z0
        w[1] += z1
        w[2] += z2
        for i in range(3):
            t[i] = ao[i]
        _add_rigid_accel(t, al, w, c[k, 0] - p[k, 0], c[k, 1] - p[k, 1], c[k, 2] - p[k, 2])
        Iw0 = Iw[k, 0, 0] * w[0] + Iw[k, 0, 1] * w[1] + Iw[k, 0, 2] * w[2]
        Iw1 = Iw[k, 1, 0] * w[0] + Iw[k, 1, 1] * w[1] + Iw[k, 1, 2] * w[2]
        Iw2 = Iw[k, 2, 0] * w[0] + Iw[k, 2, 1] * w[1] + Iw[k, 2, 2] * w[2]
        for i in range(3):
            F[k, i] = mass[k] * t[i]
            N[k, i] = Iw[k, i, 0] * al[0] + Iw[k, i, 1] * al[1] + Iw[k, i, 2] * al[2]
        N[k, 0] += w[1] * Iw2 - w[2] * Iw1
        N[k, 1] += w[2] * Iw0 - w[0] * Iw2
        N[k, 2] += w[0] * Iw1 - w[1] * Iw0
    for i in range(3):
        f[i] = 0.0
        m[i] = 0.0
    for k in range(n - 1, -1, -1):
        # Force f and moment m (about this joint's origin) that joint k carries.
        if k < n - 1:
            r0, r1, r2 = p[k + 1, 0] - p[k, 0], p[k + 1, 1] - p[k, 1], p[k + 1, 2] - p[k, 2]
            m[0] += r1 * f[2] - r2 * f[1]
            m[1] += r2 * f[0] - r0 * f[2]
            m[2] += r0 * f[1] - r1 * f[0]
        r0, r1, r2 = c[k, 0] - p[k, 0], c[k, 1] - p[k, 1], c[k, 2] - p[k, 2]
        m[0] += N[k, 0] + r1 * F[k, 2] - r2 * F[k, 1]
        m[1] += N[k, 1] + r2 * F[k, 0] - r0 * F[k, 2]
        m[2] += N[k, 2] + r0 * F[k, 1] - r1 * F[k, 0]
        for i in range(3):
            f[i] += F[k, i]
        bias[k] = z[k, 0] * m[0] + z[k, 1] * m[1] + z[k, 2] * m[2]


@njit(cache=True)
def arm_terms(
    q: np.ndarray,
    qd: np.ndarray,
    placements: np.ndarray,
    mass: np.ndarray,
    com: np.ndarray,
    inertia: np.ndarray,
    T_last_tcp: np.ndarray,
    gravity: np.ndarray,
):
    """TCP pose and Jacobian, mass matrix and gravity-plus-Coriolis torques of a serial arm.

    Every joint turns about its own z axis; all results are in the arm's base frame. ``n``
    must be :data:`N_JOINTS`.

    Args:
        q: Joint positions, rad, (n,).
        qd: Joint speeds, rad/s, (n,).
        placements: Pose of each joint's frame in its parent's at zero angle, (n, 4, 4).
        mass: Mass moved by each joint (its link and any links fixed to it), kg, (n,).
        com: Centre of that mass in the joint's frame, m, (n, 3).
        inertia: Its inertia about the centre, joint frame, kg m^2, (n, 3, 3).
        T_last_tcp: The TCP's pose in the last joint's frame, (4, 4).
        gravity: Gravity in the base frame, m/s^2, (3,).

    Returns:
        ``(T (4, 4), J (6, n) rows v then omega, M (n, n), bias (n,))``: ``bias`` is what
        inverse dynamics gives at zero joint acceleration (gravity, Coriolis, centrifugal).
    """
    n = N_JOINTS
    if q.shape[0] != n or qd.shape[0] != n or placements.shape[0] != n:
        raise ValueError("the arm kernel is compiled for N_JOINTS joints")
    T = np.empty((4, 4))
    J = np.empty((6, n))
    M = np.empty((n, n))
    bias = np.empty(n)
    _arm_terms_into(q, qd, placements, mass, com, inertia, T_last_tcp, gravity, T, J, M, bias,
                    np.empty(arm_terms_work_size(n)))  # fmt: skip
    return T, J, M, bias


def pack_params(
    placements: np.ndarray,
    mass: np.ndarray,
    com: np.ndarray,
    inertia: np.ndarray,
    T_last_tcp: np.ndarray,
    gravity: np.ndarray,
    stiffness: np.ndarray,
    damping6: np.ndarray,
    force_ff: np.ndarray,
    tau_max: np.ndarray,
    gains: np.ndarray,
) -> np.ndarray:
    """The arm's model and the law's gains in one float vector for :func:`control_torques`.

    The model is :func:`arm_terms`'s arguments after ``qd``, the gains are
    :func:`impedance_torques`'s; ``gains`` holds ``(dt, rot_stiffness, null_stiffness,
    null_damping, jjt_reg)``.
    """
    n = N_JOINTS
    shapes = ((n, 4, 4), (n,), (n, 3), (n, 3, 3), (4, 4), (3,), (3,), (6,), (3,), (n,), (5,))
    parts = (placements, mass, com, inertia, T_last_tcp, gravity, stiffness, damping6,
             force_ff, tau_max, gains)  # fmt: skip
    for a, shape in zip(parts, shapes, strict=True):
        if np.shape(a) != shape:
            raise ValueError(f"expected shape {shape}, got {np.shape(a)}")
    params = np.concatenate([np.asarray(a, dtype=float).ravel() for a in parts])
    assert params.size == params_size(n)
    return params


@njit(cache=True)
def control_torques(
    state: np.ndarray,
    T_d: np.ndarray,
    q_null: np.ndarray,
    params: np.ndarray,
    work: np.ndarray,
    tau: np.ndarray,
) -> None:
    """One physics step of the impedance controller from the joint state, allocating nothing.

    :func:`arm_terms` then :func:`impedance_torques` on the packed model and gains.

    Args:
        state: Joint positions (rad) and speeds (rad/s), (2, n).
        T_d: Desired TCP pose, base frame, (4, 4).
        q_null: Posture the nullspace spring pulls towards, (n,).
        params: The model and gains from :func:`pack_params`.
        work: Scratch, :func:`control_work_size` floats.
        tau: Receives the joint torques, N m, (n,).
    """
    n = N_JOINTS
    if state.shape != (2, n) or tau.shape[0] != n or params.shape[0] != params_size(n) or (
        work.shape[0] < control_work_size(n)
    ):
        raise ValueError("state, tau, params or work has the wrong size for N_JOINTS joints")
    q = state[0]
    qd = state[1]
    o = 0
    placements = _view3(params, o, n, 4, 4)
    o += 16 * n
    mass = params[o : o + n]
    o += n
    com = _view2(params, o, n, 3)
    o += 3 * n
    inertia = _view3(params, o, n, 3, 3)
    o += 9 * n
    T_last_tcp = _view2(params, o, 4, 4)
    gravity = params[o + 16 : o + 19]
    stiffness = params[o + 19 : o + 22]
    damping6 = params[o + 22 : o + 28]
    force_ff = params[o + 28 : o + 31]
    o += 31
    tau_max = params[o : o + n]
    o += n
    dt, rot_stiffness, null_stiffness = params[o], params[o + 1], params[o + 2]
    null_damping, jjt_reg = params[o + 3], params[o + 4]
    T = _view2(work, 0, 4, 4)
    o = 16
    J = _view2(work, o, 6, n)
    o += 6 * n
    M = _view2(work, o, n, n)
    o += n * n
    bias = work[o : o + n]
    o += n
    na = arm_terms_work_size(n)
    _arm_terms_into(q, qd, placements, mass, com, inertia, T_last_tcp, gravity, T, J, M, bias,
                    work[o : o + na])  # fmt: skip
    o += na
    _impedance_into(
        q, qd, T, J, M, T_d, q_null, stiffness, damping6, force_ff, bias, tau_max,
        dt, rot_stiffness, null_stiffness, null_damping, jjt_reg,
        work[o : o + impedance_work_size(n)], tau,
    )  # fmt: skip
