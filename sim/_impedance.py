"""Compiled Cartesian impedance law of the emulated arms (one call per physics step).

The same law as :func:`sim.arm.impedance_law` (the readable numpy reference the tests compare
against), written as loops over 6- and 7-vectors: numpy spends most of its time on the
overhead of ~35 small array operations per step, here the call costs what the arithmetic costs.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _cholesky_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A^-1 B`` for a symmetric positive definite ``A`` (n, n) (lower triangle read), B (n, m)."""
    n = A.shape[0]
    L = np.zeros((n, n))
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
    X = B.copy()
    m = B.shape[1]
    for c in range(m):
        for i in range(n):
            s = X[i, c]
            for k in range(i):
                s -= L[i, k] * X[k, c]
            X[i, c] = s / L[i, i]
        for i in range(n - 1, -1, -1):
            s = X[i, c]
            for k in range(i + 1, n):
                s -= L[k, i] * X[k, c]
            X[i, c] = s / L[i, i]
    return X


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
    n = 7
    # Springs along the desired tool axes, and the commanded force.
    e = np.empty(3)
    for i in range(3):
        e[i] = T_d[i, 3] - T[i, 3]
    f_tool = np.empty(3)
    for j in range(3):
        s = 0.0
        for i in range(3):
            s += T_d[i, j] * e[i]
        f_tool[j] = stiffness[j] * s + force_ff[j]
    wrench = np.empty(6)
    for i in range(3):
        wrench[i] = T_d[i, 0] * f_tool[0] + T_d[i, 1] * f_tool[1] + T_d[i, 2] * f_tool[2]
    # Orientation error: the skew part of E = R_d R^T.
    E = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            E[i, j] = T_d[i, 0] * T[j, 0] + T_d[i, 1] * T[j, 1] + T_d[i, 2] * T[j, 2]
    h = 0.5 * rot_stiffness
    wrench[3] = h * (E[2, 1] - E[1, 2])
    wrench[4] = h * (E[0, 2] - E[2, 0])
    wrench[5] = h * (E[1, 0] - E[0, 1])
    # Nullspace projector I - J^T (J J^T + reg)^-1 J.
    A = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(n):
                s += J[i, k] * J[j, k]
            A[i, j] = s
        A[i, i] += jjt_reg
    X = _cholesky_solve(A, J)
    null = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(6):
                s += J[k, i] * X[k, j]
            null[i, j] = (1.0 if i == j else 0.0) - s
    # Joint-space damping D = Jt^T diag(d) Jt + d_null N, Jt the Jacobian in tool axes.
    Jt = np.empty((6, n))
    for k in range(n):
        for i in range(3):
            Jt[i, k] = T_d[0, i] * J[0, k] + T_d[1, i] * J[1, k] + T_d[2, i] * J[2, k]
        for i in range(3, 6):
            Jt[i, k] = J[i, k]
    D = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(6):
                s += Jt[k, i] * damping6[k] * Jt[k, j]
            D[i, j] = s + null_damping * null[i, j]
    # Implicit damping: the speed the next step will have, (M + dt D)^-1 M qd.
    B = np.empty((n, n))
    rhs = np.empty((n, 1))
    for i in range(n):
        s = 0.0
        for j in range(n):
            m = M_upper[i, j] if i <= j else M_upper[j, i]
            B[i, j] = m + dt * D[i, j]
            s += m * qd[j]
        rhs[i, 0] = s
    qd_next = _cholesky_solve(B, rhs)
    posture = np.empty(n)
    for j in range(n):
        posture[j] = null_stiffness * (q_null[j] - q[j])
    tau = np.empty(n)
    for i in range(n):
        s = bias[i]
        for k in range(6):
            s += J[k, i] * wrench[k]
        for j in range(n):
            s += null[i, j] * posture[j] - D[i, j] * qd_next[j, 0]
        tau[i] = min(max(s, -tau_max[i]), tau_max[i])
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

    Every joint turns about its own z axis; all results are in the arm's base frame.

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
    n = q.shape[0]
    R = np.empty((n, 3, 3))
    p = np.empty((n, 3))
    c = np.empty((n, 3))
    Rp = np.eye(3)
    pp = np.zeros(3)
    for k in range(n):
        A = placements[k]
        cq, sq = np.cos(q[k]), np.sin(q[k])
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
        Rp = R[k]
        pp = p[k]
    T = np.eye(4)
    for i in range(3):
        for j in range(3):
            T[i, j] = Rp[i, 0] * T_last_tcp[0, j] + Rp[i, 1] * T_last_tcp[1, j] + (
                Rp[i, 2] * T_last_tcp[2, j]
            )
        T[i, 3] = pp[i] + Rp[i, 0] * T_last_tcp[0, 3] + Rp[i, 1] * T_last_tcp[1, 3] + (
            Rp[i, 2] * T_last_tcp[2, 3]
        )
    # Joint axes (the frames' z) and the TCP's geometric Jacobian.
    z = np.empty((n, 3))
    for k in range(n):
        for i in range(3):
            z[k, i] = R[k, i, 2]
    J = np.empty((6, n))
    for k in range(n):
        d0, d1, d2 = T[0, 3] - p[k, 0], T[1, 3] - p[k, 1], T[2, 3] - p[k, 2]
        J[0, k] = z[k, 1] * d2 - z[k, 2] * d1
        J[1, k] = z[k, 2] * d0 - z[k, 0] * d2
        J[2, k] = z[k, 0] * d1 - z[k, 1] * d0
        J[3, k] = z[k, 0]
        J[4, k] = z[k, 1]
        J[5, k] = z[k, 2]
    # Inertias about the centres in the base frame, R I R^T.
    Iw = np.empty((n, 3, 3))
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
    V = np.zeros((n, n, 3))
    for k in range(n):
        for i in range(k + 1):
            d0, d1, d2 = c[k, 0] - p[i, 0], c[k, 1] - p[i, 1], c[k, 2] - p[i, 2]
            V[k, i, 0] = z[i, 1] * d2 - z[i, 2] * d1
            V[k, i, 1] = z[i, 2] * d0 - z[i, 0] * d2
            V[k, i, 2] = z[i, 0] * d1 - z[i, 1] * d0
    M = np.zeros((n, n))
    Iz = np.empty(3)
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
    w = np.zeros(3)
    al = np.zeros(3)
    ao = np.empty(3)
    for i in range(3):
        ao[i] = -gravity[i]
    F = np.empty((n, 3))
    N = np.empty((n, 3))
    t = np.empty(3)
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
    bias = np.empty(n)
    f = np.zeros(3)
    m = np.zeros(3)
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
    return T, J, M, bias


@njit(cache=True)
def control_torques(
    q: np.ndarray,
    qd: np.ndarray,
    placements: np.ndarray,
    mass: np.ndarray,
    com: np.ndarray,
    inertia: np.ndarray,
    T_last_tcp: np.ndarray,
    gravity: np.ndarray,
    T_d: np.ndarray,
    q_null: np.ndarray,
    stiffness: np.ndarray,
    damping6: np.ndarray,
    force_ff: np.ndarray,
    tau_max: np.ndarray,
    gains: np.ndarray,
) -> np.ndarray:
    """One physics step of the impedance controller from the joint state: :func:`arm_terms`
    then :func:`impedance_torques`, in one call. ``gains`` holds ``(dt, rot_stiffness,
    null_stiffness, null_damping, jjt_reg)``.
    """
    T, J, M, bias = arm_terms(q, qd, placements, mass, com, inertia, T_last_tcp, gravity)
    return impedance_torques(
        q, qd, T, J, M, T_d, q_null, stiffness, damping6, force_ff, bias, tau_max,
        gains[0], gains[1], gains[2], gains[3], gains[4],
    )  # fmt: skip
