"""The piecewise cubic Hermite curve through timed knots: the one every layer interpolates.

A timed joint trajectory is knots ``(t, q, qd)``; between two knots the motion is the cubic
with those end positions and velocities. The planner verifies its limits on this curve, the
HAL checks commands on it, and the emulated controllers follow it, so they all agree on what
a trajectory means.
"""

from __future__ import annotations

import numpy as np


def hermite(
    t_k: np.ndarray, q_k: np.ndarray, qd_k: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The curve at times ``t`` (m,): q, qd, qdd, qddd (m, d).

    Args:
        t_k: Knot times, s, (n,), strictly increasing, n >= 2.
        q_k: Knot positions, (n, d).
        qd_k: Knot velocities, (n, d).
        t: Query times, s; outside the knots they are clamped to the ends. A time on a knot
            starts the segment after it.
    """
    t_k, q_k, qd_k = np.asarray(t_k, float), np.asarray(q_k, float), np.asarray(qd_k, float)
    t = np.clip(np.asarray(t, float), t_k[0], t_k[-1])
    i = np.clip(np.searchsorted(t_k, t, side="right") - 1, 0, len(t_k) - 2)
    h = (t_k[i + 1] - t_k[i])[:, None]
    s = (t - t_k[i])[:, None] / h
    p0, p1, v0, v1 = q_k[i], q_k[i + 1], qd_k[i] * h, qd_k[i + 1] * h
    s2, s3 = s * s, s * s * s
    q = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * v0 + (-2 * s3 + 3 * s2) * p1 \
        + (s3 - s2) * v1  # fmt: skip
    dq = (6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * v0 + (-6 * s2 + 6 * s) * p1 \
        + (3 * s2 - 2 * s) * v1  # fmt: skip
    ddq = (12 * s - 6) * p0 + (6 * s - 4) * v0 + (6 - 12 * s) * p1 + (6 * s - 2) * v1
    dddq = 12 * p0 + 6 * v0 - 12 * p1 + 6 * v1
    return q, dq / h, ddq / h**2, np.broadcast_to(dddq / h**3, q.shape)
