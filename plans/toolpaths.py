"""Drape tool paths: geodesic roller strokes on the mold, as waypoints with frames (Sec. 5).

A stroke is the shortest curve on the mold between two end points, found by minimising the
discrete path energy with the points held on the surface. Each waypoint's frame is the
roller's TCP target: z along the surface normal into the mold (the pressing direction), x
along the direction of travel and y along the roller's axis.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from plans.drape.kinematic import KinematicDrape
from plans.errors import InfeasibleError
from plans.job import StrokeSpec
from plans.material import Process
from plans.mold import Mold
from plans.surface import Surface


@dataclass(frozen=True)
class DrapePath:
    """One roller stroke.

    Attributes:
        stage: The stage it conforms (1-based).
        positions: Waypoint positions in the mold frame, ``(n, 3)``, m, on the mold surface.
        rotations: Waypoint frames ``(n, 3, 3)``; columns are the frame's x (travel), y (roller
            axis) and z (surface normal pointing into the mold) axes in the mold frame.
    """

    stage: int
    positions: np.ndarray
    rotations: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.positions)
        if self.positions.shape != (n, 3) or self.rotations.shape != (n, 3, 3) or n < 2:
            raise ValueError("a drape path needs (n, 3) positions and (n, 3, 3) frames, n >= 2")

    @property
    def poses(self) -> np.ndarray:
        """Waypoint poses ``T_mold_waypoint`` as ``(n, 4, 4)``."""
        T = np.tile(np.eye(4), (len(self.positions), 1, 1))
        T[:, :3, :3] = self.rotations
        T[:, :3, 3] = self.positions
        return T

    @property
    def length_m(self) -> float:
        """Length along the waypoints, m."""
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())


def geodesic(surface: Surface, start: np.ndarray, end: np.ndarray, spacing: float) -> np.ndarray:
    """Shortest curve on ``surface`` between two surface-frame points, as ``(n, 3)`` points.

    See :func:`geodesics`, which solves many at once.
    """
    return geodesics(
        surface, np.asarray(start, float)[None], np.asarray(end, float)[None], spacing
    )[0]


def geodesics(
    surface: Surface, starts: np.ndarray, ends: np.ndarray, spacing: float
) -> list[np.ndarray]:
    """Shortest curves on ``surface`` between pairs of surface-frame points ``(k, 3)``.

    Minimises the discrete energy ``sum |P[i+1] - P[i]|**2`` over the interior points with
    ``P = (u, v, f(u, v))``; its minimisers are geodesics with evenly spaced points. The
    gradient is analytic, and all curves are solved as one separable problem (one solver
    call instead of one per stroke). ``spacing`` (m) bounds the distance between points.
    """
    starts = np.asarray(starts, float).reshape(-1, 3)
    ends = np.asarray(ends, float).reshape(-1, 3)
    chord = np.linalg.norm(ends - starts, axis=1)
    n_seg = np.maximum(1, np.ceil(chord * 1.1 / spacing).astype(int))  # the arc is longer
    curves: list[np.ndarray] = [np.zeros((0, 3))] * len(starts)
    todo = np.arange(len(starts))
    while len(todo):
        solved = _shortest_batch(surface, starts[todo], ends[todo], n_seg[todo])
        again = []
        for k, curve in zip(todo, solved, strict=False):
            longest = float(np.linalg.norm(np.diff(curve, axis=0), axis=1).max())
            if longest <= spacing * (1 + 1e-9):
                curves[k] = curve
            else:
                n_seg[k] = int(math.ceil(n_seg[k] * longest / spacing)) + 1
                again.append(k)
        todo = np.array(again, dtype=int)
    return curves


def _shortest_batch(
    surface: Surface, starts: np.ndarray, ends: np.ndarray, n_seg: np.ndarray
) -> list[np.ndarray]:
    """Minimise the discrete path energy of several curves with ``n_seg`` segments each."""
    n_pts = n_seg + 1
    first = np.concatenate([[0], np.cumsum(n_pts)[:-1]])
    total = int(n_pts.sum())
    curve_of = np.repeat(np.arange(len(n_seg)), n_pts)
    t = (np.arange(total) - first[curve_of]) / n_seg[curve_of]
    P0 = (1.0 - t)[:, None] * starts[curve_of] + t[:, None] * ends[curve_of]
    last = first + n_seg
    free = np.ones(total, dtype=bool)
    free[first] = False
    free[last] = False
    is_last = np.zeros(total, dtype=bool)
    is_last[last] = True
    seg_a = np.flatnonzero(~is_last)  # segment i joins point seg_a[i] to the next point
    seg_b = seg_a + 1
    P = P0.copy()
    P[first] = starts
    P[last] = ends

    def energy(x: np.ndarray) -> tuple[float, np.ndarray]:
        uv = x.reshape(-1, 2)
        w, wu, wv = surface.field.eval(uv[:, 0], uv[:, 1])
        P[free, :2] = uv
        P[free, 2] = w
        d = P[seg_b] - P[seg_a]
        dE = np.zeros_like(P)
        np.add.at(dE, seg_b, 2.0 * d)
        np.add.at(dE, seg_a, -2.0 * d)
        dEf = dE[free]
        g = np.column_stack([dEf[:, 0] + dEf[:, 2] * wu, dEf[:, 1] + dEf[:, 2] * wv])
        return float((d * d).sum()), g.ravel()

    if free.any():
        res = minimize(
            energy,
            P0[free, :2].ravel(),
            jac=True,
            method="L-BFGS-B",
            options={"maxiter": 5000, "gtol": 1e-13, "ftol": 1e-16},
        )
        energy(res.x)
    return [P[a : a + n].copy() for a, n in zip(first, n_pts, strict=False)]


def frames_along(surface: Surface, p_surface: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and frames in the mold frame for a curve of surface-frame points ``(n, 3)``.

    The frame is the roller's TCP target: z into the mold (the direction the roller presses,
    the TCP's z pointing out of the roller at its contact line), x along the travel, y along
    the roller's axis.
    """
    n_s = surface.normal_surface(p_surface[:, 0], p_surface[:, 1])
    pos = surface.to_mold(p_surface)
    z = -surface.to_mold(n_s)
    tangent = np.gradient(pos, axis=0)
    x = tangent - np.einsum("ij,ij->i", tangent, z)[:, None] * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return pos, np.stack([x, y, z], axis=2)


def _bilinear_grid(values: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Interpolate ``values (rows, cols, ...)`` at fractional node coordinates."""
    rows, cols = values.shape[:2]
    r0 = np.clip(np.floor(r).astype(int), 0, rows - 2)
    c0 = np.clip(np.floor(c).astype(int), 0, cols - 2)
    fr = (r - r0)[(...,) + (None,) * (values.ndim - 2)]
    fc = (c - c0)[(...,) + (None,) * (values.ndim - 2)]
    return (
        (1 - fr) * (1 - fc) * values[r0, c0]
        + (1 - fr) * fc * values[r0, c0 + 1]
        + fr * (1 - fc) * values[r0 + 1, c0]
        + fr * fc * values[r0 + 1, c0 + 1]
    )


def _nearest_distance(nodes: np.ndarray, traces: list[np.ndarray], chunk: int = 2_000_000):
    """Distance (n,) from each of ``nodes (n, 3)`` to the nearest point of ``traces``.

    The plain pairwise formula, in blocks of traces points (memory), so that the result does
    not depend on the blocking; inf for no trace points.
    """
    d = np.full(len(nodes), np.inf)
    if not traces:
        return d
    pts = np.concatenate(traces)
    step = max(1, chunk // max(len(nodes), 1))
    for a in range(0, len(pts), step):
        blk = pts[a : a + step]
        d = np.minimum(d, np.sqrt(((nodes[:, None, :] - blk[None, :, :]) ** 2).sum(-1)).min(1))
    return d


def auto_drape_paths(
    mold: Mold,
    drape: KinematicDrape,
    stage: np.ndarray,
    geodesic_m: np.ndarray,
    process: Process,
    check_ends: Callable[[np.ndarray], None] | None = None,
) -> tuple[DrapePath, ...]:
    """Strokes that cover every stage, rolling out from the seed as a technician does.

    Strokes run along rays out of the seed in the ply's material directions, each over the
    stretch of the ray that lies in the stage (the band of a ring or strip, the part of an
    expert's polygon), never onto ply of a later stage. A stage gets as many rays as keep
    neighbouring strokes one roller width apart at its outer edge; any node still farther
    than half a roller width from every stroke of its stage (where the ply's edge clips the
    stage) gets a stroke through it, so the roller passes over every node of every stage.

    ``check_ends``, if given, is called with the mold-frame end points ``(n, 3)`` of the
    strokes along the evenly spaced rays (a subset of the waypoints) before the coverage
    strokes and the geodesics are computed; it may raise to stop early (the reach check).
    """
    rows, cols = drape.shape
    rs, cs = drape.seed_node
    n_stages = int(stage.max())
    surface = mold.surface
    nodes_s = surface.to_surface(drape.nodes)
    half_width = 0.5 * process.roller_width_m
    min_len = half_width / drape.link_m  # in links

    def ray_strokes(theta: float, s: int, t_node: float | None = None):
        """Strokes of stage ``s`` along one ray: ``[(ends (2, 3), trace (m, 3)), ...]``."""
        dr, dc = math.sin(theta), math.cos(theta)
        # Walk the material ray from the seed to the ply's boundary, in 1/8 links.
        t_r = np.inf if abs(dr) < 1e-12 else ((rows - 1 - rs) / dr if dr > 0 else -rs / dr)
        t_c = np.inf if abs(dc) < 1e-12 else ((cols - 1 - cs) / dc if dc > 0 else -cs / dc)
        t_max = float(min(t_r, t_c))
        t = np.linspace(0.0, t_max, max(2, int(t_max * 8) + 1))
        rr = np.clip(np.rint(rs + t * dr).astype(int), 0, rows - 1)
        cc = np.clip(np.rint(cs + t * dc).astype(int), 0, cols - 1)
        inside = stage[rr, cc] == s
        if t_node is not None:
            inside &= np.abs(t - t_node) <= max(min_len, 0.5)
        out = []
        # Each run of the ray inside the stage is one stroke.
        edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2] - 1, strict=True):
            t_in, t_out = float(t[a]), float(t[b])
            if t_out - t_in < min_len:  # the roller cannot press a shorter stroke sensibly
                grow = 0.5 * (min_len - (t_out - t_in))
                t_in, t_out = max(0.0, t_in - grow), min(t_max, t_out + grow)
            if t_out - t_in < 0.25:
                continue
            ends = _bilinear_grid(
                nodes_s,
                np.array([rs + t_in * dr, rs + t_out * dr]),
                np.array([cs + t_in * dc, cs + t_out * dc]),
            )
            # The ray mapped through the net is close to the stroke's geodesic: good enough
            # to decide coverage before the exact curves are solved, all at once, at the end.
            tt = np.linspace(t_in, t_out, max(2, int((t_out - t_in) * 4) + 1))
            trace = _bilinear_grid(drape.nodes, rs + tt * dr, cs + tt * dc)
            out.append((ends, trace))  # the ends are put on the skin all at once, below
        return out

    geo = geodesic_m
    rr_all, cc_all = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    # The rays of every stage first: their end points are waypoints of the final paths (the
    # geodesics keep their ends), which ``check_ends`` may refuse before the costlier rest.
    first: list[list[tuple[np.ndarray, np.ndarray]]] = []
    for s in range(1, n_stages + 1):
        members = stage == s
        r_out = float(geo[members].max())
        n_dir = max(
            4, int(math.ceil(2.0 * math.pi * max(r_out, half_width) / process.roller_width_m))
        )
        strokes = []
        for theta in np.arange(n_dir) * (2.0 * math.pi / n_dir):
            strokes.extend(ray_strokes(float(theta), s))
        first.append(strokes)
    if check_ends is not None:
        ends_s = [e for strokes in first for e, _ in strokes]
        if ends_s:
            check_ends(surface.to_mold(surface.project_surface(np.concatenate(ends_s))))
    planned: list[tuple[int, np.ndarray]] = []  # (stage, end points in the surface frame)
    for s in range(1, n_stages + 1):
        members = stage == s
        strokes = first[s - 1]
        nodes = drape.nodes[members]
        # Each node's distance to the nearest trace point, kept up to date as strokes are
        # added (the minimum over the union is the minimum of the two minima).
        d = _nearest_distance(nodes, [tr for _, tr in strokes])
        for _ in range(int(members.sum()) + 1):  # each pass covers the node it aims at
            far = d > half_width
            if not far.any():
                break
            k = int(np.argmax(np.where(far, d, -1.0)))
            r, c = rr_all[members][k], cc_all[members][k]
            if (r, c) == (rs, cs):
                theta, t_node = 0.0, 0.0
            else:
                theta, t_node = math.atan2(r - rs, c - cs), math.hypot(r - rs, c - cs)
            extra = ray_strokes(theta, s, t_node)
            if not extra:
                raise InfeasibleError(  # pragma: no cover - the node lies on its own ray
                    f"cannot route a drape path over node (row {r}, col {c}) of stage {s}"
                )
            strokes.extend(extra)
            d = np.minimum(d, _nearest_distance(nodes, [tr for _, tr in extra]))
        planned.extend((s, ends) for ends, _ in strokes)
    # Projection is pointwise (a fixed number of Gauss-Newton steps), so one call for all
    # strokes gives each the ends it would get alone.
    if not planned:
        return ()
    ends_all = surface.project_surface(np.concatenate([e for _, e in planned]))
    curves = geodesics(surface, ends_all[0::2], ends_all[1::2], process.waypoint_spacing_m)
    return tuple(
        DrapePath(s, *frames_along(surface, c)) for (s, _), c in zip(planned, curves, strict=True)
    )


def stroke_paths(
    mold: Mold, strokes: tuple[tuple[StrokeSpec, ...], ...], process: Process
) -> tuple[DrapePath, ...]:
    """Geodesic strokes between the expert's end points (top view, z taken from the mold)."""
    surface = mold.surface
    paths = []
    for s, stage_strokes in enumerate(strokes, start=1):
        for j, st in enumerate(stage_strokes):
            xy = np.array([st.start_xy, st.end_xy])
            on = mold.footprint.contains(xy[:, 0], xy[:, 1])
            if not on.all():
                which = "start_mm" if not on[0] else "end_mm"
                raise InfeasibleError(
                    f"drape path {j} of stage {s}: {which} "
                    f"({xy[int(on[0]), 0] * 1e3:.0f}, {xy[int(on[0]), 1] * 1e3:.0f}) mm is off "
                    f"mold '{mold.name}'; pick end points on the mold"
                )
            p_mold = np.column_stack([xy, mold.height(xy)])
            ends = surface.project_surface(surface.to_surface(p_mold))
            curve = geodesic(surface, ends[0], ends[1], process.waypoint_spacing_m)
            pos, rot = frames_along(surface, curve)
            paths.append(DrapePath(s, pos, rot))
    return tuple(paths)
