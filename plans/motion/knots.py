"""A timeline as knots (t, q, qd) and the cubic Hermite interpolation the robots run them by.

The HAL and the emulator interpolate a trajectory's knots by cubic Hermite segments; knots
taken every :data:`KNOT_S` from the planned motion make that interpolation the motion itself
(within micro-radians, measured by :func:`reconstruction_error`).
"""

from __future__ import annotations

import numpy as np

from plans.hermite import hermite
from plans.motion.legs import Piece

__all__ = ["hermite", "reconstruction_error", "timeline_knots"]

#: Knot spacing of moving pieces (s). Standing still needs its two ends only.
KNOT_S = 0.01
#: Knots closer than this are merged, the switch of a profile kept (s).
MIN_GAP_S = 1e-3


def piece_times(piece: Piece, step_s: float) -> np.ndarray:
    """Knot times within a piece (from its start), both ends included.

    At most ``step_s`` apart, and at every time where the piece's highest derivative
    switches (a stroke's grid points, a Ruckig profile's phases), so that no cubic segment
    spans a switch: the interpolation's acceleration then stays that of the motion.
    """
    if piece.kind == "dwell":
        return np.array([0.0, piece.duration_s])
    n = max(1, int(np.ceil(piece.duration_s / step_s - 1e-9)))
    t = np.linspace(0.0, piece.duration_s, n + 1)
    switches = piece.switch_times()
    switches = switches[(switches > MIN_GAP_S) & (switches < piece.duration_s - MIN_GAP_S)]
    if len(switches):
        # A regular knot next to a switch goes: a cubic over a few microseconds is
        # ill-conditioned, and the switch is the knot that matters.
        j = np.searchsorted(switches, t)
        near = np.minimum(np.abs(t - switches[np.clip(j - 1, 0, len(switches) - 1)]),
                          np.abs(t - switches[np.clip(j, 0, len(switches) - 1)]))  # fmt: skip
        keep = near > MIN_GAP_S
        keep[0] = keep[-1] = True
        t = _thinned(np.union1d(t[keep], switches), MIN_GAP_S)
    return t


def _thinned(t: np.ndarray, gap_s: float) -> np.ndarray:
    """Sorted knot times with none closer than ``gap_s`` to the one before; both ends kept.

    Two profile switches microseconds apart (a stretched Ruckig leg's near-empty phase) would
    make a cubic over microseconds, whose jerk is the rounding of its end values, not the
    motion's; the segment over both keeps the motion within micro-radians.
    """
    out = [t[0]]
    for x in t[1:-1]:
        if x - out[-1] > gap_s and t[-1] - x > gap_s:
            out.append(x)
    out.append(t[-1])
    return np.array(out)


def timeline_knots(
    pieces: list[tuple[float, int, Piece]], step_s: float = KNOT_S
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Knots ``(t (n,), q (n, 7), qd (n, 7))`` of back-to-back pieces on the shared clock.

    Pieces meet at rest, so the knot at each join is taken once.
    """
    ts, qs, qds = [], [], []
    for t0, _, p in pieces:
        t = piece_times(p, step_s)
        q, qd, _ = p.at(t)
        if ts:
            t, q, qd = t[1:], q[1:], qd[1:]
        ts.append(t0 + t)
        qs.append(q)
        qds.append(qd)
    return np.concatenate(ts), np.concatenate(qs), np.concatenate(qds)


def reconstruction_error(
    pieces: list[tuple[float, int, Piece]],
    knots: tuple[np.ndarray, np.ndarray, np.ndarray],
    dt_s: float = 1e-3,
) -> float:
    """Largest joint difference (rad) between the planned motion and its knots' interpolation."""
    worst = 0.0
    for t0, _, p in pieces:
        if p.kind == "dwell" or p.duration_s <= 0.0:
            continue
        t = np.arange(0.0, p.duration_s, dt_s)
        q, _, _ = p.at(t)
        qh, _, _, _ = hermite(*knots, t0 + t)
        worst = max(worst, float(np.abs(q - qh).max()))
    return worst
