"""Uniform-time sampling of a timed joint trajectory's cubic Hermite interpolation.

The emulated controllers need one reference per physics step; this module only interpolates
(no limit checks: the HAL refused bad trajectories before they reached the emulator).
"""

from __future__ import annotations

import numpy as np


def sample_hermite(
    times_s: np.ndarray, q: np.ndarray, qd: np.ndarray, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sample the piecewise cubic Hermite curve through ``(times_s, q, qd)`` every ``dt_s``.

    Args:
        times_s: Sample times, s, shape (n,), strictly increasing.
        q: Positions at the samples, shape (n, d).
        qd: Velocities at the samples, shape (n, d).
        dt_s: Output period, s.

    Returns:
        ``(q_ref, qd_ref)`` of shape (m, d) at ``t_k = t_0 + k dt_s`` for k = 1..m, the last at
        or just past the end time (clamped to the end sample): the reference for each step.
    """
    t = np.asarray(times_s, dtype=float)
    q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
    m = max(1, int(np.ceil((t[-1] - t[0]) / dt_s - 1e-9)))
    tk = np.minimum(t[0] + dt_s * np.arange(1, m + 1), t[-1])
    i = np.clip(np.searchsorted(t, tk, side="right") - 1, 0, len(t) - 2)
    h = (t[i + 1] - t[i])[:, None]
    s = ((tk - t[i])[:, None]) / h
    s2, s3 = s * s, s * s * s
    p0, p1, v0, v1 = q[i], q[i + 1], qd[i] * h, qd[i + 1] * h
    q_ref = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * v0 + (-2 * s3 + 3 * s2) * p1
    q_ref = q_ref + (s3 - s2) * v1
    dq = (6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * v0 + (-6 * s2 + 6 * s) * p1
    qd_ref = (dq + (3 * s2 - 2 * s) * v1) / h
    return q_ref, qd_ref
