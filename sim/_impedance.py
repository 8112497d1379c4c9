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
