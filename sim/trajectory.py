"""Uniform-time sampling of a timed joint trajectory's cubic Hermite interpolation.

The emulated controllers need one reference per physics step; this module only interpolates
(no limit checks: the HAL refused bad trajectories before they reached the emulator).
"""

from __future__ import annotations

import numpy as np

from plans.hermite import hermite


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
    m = max(1, int(np.ceil((t[-1] - t[0]) / dt_s - 1e-9)))
    tk = np.minimum(t[0] + dt_s * np.arange(1, m + 1), t[-1])
    q_ref, qd_ref, _, _ = hermite(t, q, qd, tk)
    return q_ref, qd_ref
