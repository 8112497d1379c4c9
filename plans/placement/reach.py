"""Early reach check: refuse drape targets that no base in the feasible set can reach.

A necessary condition only, cheap enough to run before tool paths, distance fields or any
placement search; it never refuses targets that some base in the feasible set can reach.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plans.errors import InfeasibleError
from plans.placement.layer1 import FeasibleSet
from plans.robot.capability import ArmBounds
from plans.robot.model import Iiwa14

#: Spacing (m) of the base positions the check evaluates; its bound is exact to within
#: half a diagonal of this grid.
GRID_M = 0.01
#: A target counts as out of reach only this far beyond it (m): more than the constrained
#: IK's position tolerance, so that no target the IK would accept is refused.
MARGIN_M = 0.001


def max_reach_m(bounds: ArmBounds, T_flange_tcps: np.ndarray) -> float:
    """Largest distance (m) from the shoulder to any TCP of ``T_flange_tcps (k, 4, 4)``.

    The shoulder-wrist distance is at most ``upper + fore`` (joint 4 straight), the wrist
    centre lies ``wrist_offset_m`` from the flange, and the TCP at most its offset from the
    flange: the triangle inequality bounds the shoulder-TCP distance by their sum.
    """
    tcp = float(np.linalg.norm(np.asarray(T_flange_tcps)[..., :3, 3], axis=-1).max())
    return bounds.upper_m + bounds.fore_m + bounds.wrist_offset_m + tcp


@dataclass(frozen=True)
class ReachBound:
    """How far drape targets lie beyond the arm's reach from the best base (m).

    Attributes:
        lower_m: a lower bound on ``min over bases of max over targets`` of the distance
            from the shoulder to the target less the reach; positive means no base reaches
            every target.
        upper_m: the same quantity at the best base evaluated (an upper bound).
        farthest: the target farthest out from that base, mold frame (3,), m.
        base_xy: that base's position, mold frame (2,), m.
        reach_m: the reach used (m).
    """

    lower_m: float
    upper_m: float
    farthest: np.ndarray
    base_xy: np.ndarray
    reach_m: float


def reach_bound(
    points: np.ndarray,
    feasible: FeasibleSet,
    bounds: ArmBounds,
    reach_m: float,
    grid_m: float = GRID_M,
) -> ReachBound:
    """Bound how far ``points (n, 3)`` (mold frame) lie out of reach of every feasible base.

    The shoulder sits ``bounds.shoulder`` above the base, which stands anywhere with a gap
    to the footprint in ``[min_gap_m, max_gap_m]`` and a height in ``z_range_m`` (sector
    and keep-outs ignored: the union of every robot's set). ``f(base) = max_p |p - s| -
    reach`` is 1-Lipschitz in the base position, so its least value on a grid of spacing
    ``grid_m`` covering the set grown by half the grid's diagonal, less that half diagonal, bounds
    it from below over the whole set; its least value at grid points inside the set bounds
    it from above. Only the vertices of the points' convex hull matter
    (the farthest point of a set from any point is one of them).
    """
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    if not len(P):
        raise ValueError("reach_bound needs at least one point")
    P = _hull_vertices(P)
    s = np.asarray(bounds.shoulder, dtype=float)
    s_r = float(np.hypot(s[0], s[1]))  # the shoulder off the base axis turns with the yaw
    x0, x1, y0, y1 = feasible.footprint
    grow = grid_m / math.sqrt(2.0) + 1e-9  # every base lies within this of a grid point
    g_lo, g_hi = feasible.min_gap_m - grow, feasible.max_gap_m + grow
    # Aligned with the footprint's corner, so that rows of samples lie on the ring's edges.
    xs = x0 + grid_m * np.arange(
        -math.ceil(g_hi / grid_m), math.ceil((x1 - x0 + g_hi) / grid_m) + 1
    )
    ys = y0 + grid_m * np.arange(
        -math.ceil(g_hi / grid_m), math.ceil((y1 - y0 + g_hi) / grid_m) + 1
    )
    z_lo, z_hi = feasible.z_range_m
    n_z = max(1, int(math.ceil((z_hi - z_lo) / grid_m)) + 1)
    zs = np.linspace(z_lo, z_hi, n_z)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    gap = feasible.gap(xy)
    keep = (gap >= g_lo) & (gap <= g_hi)
    xy = xy[keep]
    # Samples inside the set itself give the upper bound (a base that exists).
    inside = (gap[keep] >= feasible.min_gap_m - 1e-9) & (gap[keep] <= feasible.max_gap_m)
    lowest = math.inf
    best = (math.inf, None, None)
    step = max(1, 2_000_000 // len(P))  # base positions per block (memory)
    for z in zs:
        dz = P[None, :, 2] - (z + s[2])
        for a in range(0, len(xy), step):
            b = xy[a : a + step]
            # From the shoulder: horizontal part less its possible offset, vertical part.
            dh = np.hypot(P[None, :, 0] - b[:, None, 0], P[None, :, 1] - b[:, None, 1])
            d = np.hypot(np.maximum(dh - s_r, 0.0), dz)
            worst = d.max(axis=1)
            lowest = min(lowest, float(worst.min()))
            w_in = np.where(inside[a : a + step], worst, np.inf)
            k = int(np.argmin(w_in))
            if w_in[k] < best[0]:
                best = (float(w_in[k]), b[k], P[int(np.argmax(d[k]))])
    dz_step = (z_hi - z_lo) / max(n_z - 1, 1)
    slack = math.sqrt(2.0 * (0.5 * grid_m) ** 2 + (0.5 * dz_step) ** 2)
    return ReachBound(lowest - slack - reach_m, best[0] - reach_m, best[2], best[1], reach_m)


def _hull_vertices(P: np.ndarray) -> np.ndarray:
    """The vertices of the convex hull of ``P (n, 3)`` (all of ``P`` when it is flat)."""
    if len(P) < 8:
        return P
    from scipy.spatial import ConvexHull, QhullError

    try:
        return P[ConvexHull(P).vertices]
    except QhullError:  # coplanar or collinear: every point may matter
        return P


def check_reach(
    points: np.ndarray,
    footprint: tuple[float, float, float, float],
    what: str = "drape paths",
    robot: Iiwa14 | None = None,
    T_flange_tcps: np.ndarray | None = None,
    feasible: FeasibleSet | None = None,
) -> ReachBound:
    """Raise :class:`InfeasibleError` when no feasible base reaches every point (n, 3).

    Args:
        points: drape targets in the mold frame (waypoints, or some of them), m.
        footprint: the mold footprint ``(x_min, x_max, y_min, y_max)``, m.
        what: what the points are, for the message.
        robot: the arm (default: the iiwa 14).
        T_flange_tcps: the tool's TCP candidates (default: the placement roller's).
        feasible: where a base may stand (default: the placement's ring round the mold).

    Returns:
        The bound, when the points may be reachable.
    """
    if T_flange_tcps is None:
        from plans.placement.tasks import placement_roller

        T_flange_tcps = placement_roller().tcp_candidates()[1]
    bounds = ArmBounds.of(robot if robot is not None else Iiwa14())
    feasible = feasible if feasible is not None else FeasibleSet(tuple(footprint))
    got = reach_bound(points, feasible, bounds, max_reach_m(bounds, T_flange_tcps))
    if got.lower_m > MARGIN_M and got.base_xy is None:  # a ring narrower than the grid
        raise InfeasibleError(
            f"the {what} are out of the draping robot's reach from every base position (at "
            f"least {got.lower_m * 1e3:.0f} mm beyond its {got.reach_m:.2f} m reach); use a "
            "smaller ply, split it into plies the robot can reach, or move the seed"
        )
    if got.lower_m > MARGIN_M:
        p, b = got.farthest, got.base_xy
        x0, x1, y0, y1 = feasible.footprint
        raise InfeasibleError(
            f"the {what} are out of the draping robot's reach from every base position: "
            f"from the best base ({b[0]:.2f}, {b[1]:.2f}) m the farthest point "
            f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m lies {got.upper_m * 1e3:.0f} mm beyond "
            f"its {got.reach_m:.2f} m reach (at least {got.lower_m * 1e3:.0f} mm from every "
            f"base within {feasible.max_gap_m:.2f} m of the {x1 - x0:.2f} x {y1 - y0:.2f} m "
            "mold); use a smaller ply, split it into plies the robot can reach, or move "
            "the seed"
        )
    return got


def check_mold_reach(mold, points: np.ndarray, what: str = "drape paths") -> ReachBound:
    """:func:`check_reach` with the defaults, for drape targets ``(n, 3)`` on ``mold``.

    The signature :func:`plans.drape.result.drape_job` calls its ``reach_check`` with.
    """
    fp = mold.footprint
    return check_reach(points, (fp.u_min, fp.u_max, fp.v_min, fp.v_max), what)
