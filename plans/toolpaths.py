"""Drape tool paths: geodesic roller strokes on the mold, as waypoints with frames (Sec. 5).

A stroke is the shortest curve on the mold between two end points, found by minimising the
discrete path energy with the points held on the surface. Each waypoint's frame has z along
the mold's outward normal, x along the direction of travel and y along the roller's axis.
"""

from __future__ import annotations

import math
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
            axis) and z (outward normal) axes in the mold frame.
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


def geodesic(
    surface: Surface, start: np.ndarray, end: np.ndarray, spacing: float
) -> np.ndarray:
    """Shortest curve on ``surface`` between two surface-frame points, as ``(n, 3)`` points.

    Minimises the discrete energy ``sum |P[i+1] - P[i]|**2`` over the interior points with
    ``P = (u, v, f(u, v))``; its minimisers are geodesics with evenly spaced points. The
    gradient is analytic. ``spacing`` (m) bounds the distance between points.
    """
    start = np.asarray(start, float)
    end = np.asarray(end, float)
    chord = float(np.linalg.norm(end - start))
    n = max(2, int(math.ceil(chord * 1.15 / spacing)))
    if n == 2:
        return np.stack([start, end])
    t = np.linspace(0.0, 1.0, n + 1)[1:-1, None]
    uv0 = (1.0 - t) * start[None, :2] + t * end[None, :2]

    def energy(x: np.ndarray) -> tuple[float, np.ndarray]:
        uv = x.reshape(-1, 2)
        w, wu, wv = surface.field.eval(uv[:, 0], uv[:, 1])
        P = np.vstack([start, np.column_stack([uv, w]), end])
        d = np.diff(P, axis=0)
        dE = 2.0 * (d[:-1] - d[1:])  # dE/dP for the interior points
        g = np.column_stack([dE[:, 0] + dE[:, 2] * wu, dE[:, 1] + dE[:, 2] * wv])
        return float((d * d).sum()), g.ravel()

    res = minimize(energy, uv0.ravel(), jac=True, method="L-BFGS-B",
                   options={"maxiter": 500, "gtol": 1e-12, "ftol": 1e-15})
    uv = res.x.reshape(-1, 2)
    w, _, _ = surface.field.eval(uv[:, 0], uv[:, 1])
    return np.vstack([start, np.column_stack([uv, w]), end])


def frames_along(surface: Surface, p_surface: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and frames in the mold frame for a curve of surface-frame points ``(n, 3)``."""
    n_s = surface.normal_surface(p_surface[:, 0], p_surface[:, 1])
    pos = surface.to_mold(p_surface)
    z = surface.to_mold(n_s)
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


def auto_drape_paths(
    mold: Mold,
    drape: KinematicDrape,
    stage: np.ndarray,
    geodesic_m: np.ndarray,
    process: Process,
) -> tuple[DrapePath, ...]:
    """Strokes that cover every stage, rolling out from the seed as a technician does.

    Stage ``s`` is the band of geodesic distance between the largest distance of stage
    ``s - 1`` and that of stage ``s``. Its strokes run radially across the band (in the ply's
    material directions, straight out of the seed), as many as keep neighbouring strokes one
    roller width apart at the band's outer edge.
    """
    rows, cols = drape.shape
    rs, cs = drape.seed_node
    n_stages = int(stage.max())
    outer = np.array([geodesic_m[stage == s].max() for s in range(1, n_stages + 1)])
    inner = np.concatenate([[0.0], outer[:-1]])
    surface = mold.surface
    nodes_s = surface.to_surface(drape.nodes)
    paths: list[DrapePath] = []
    for s in range(1, n_stages + 1):
        r_in, r_out = inner[s - 1], outer[s - 1]
        n_dir = max(4, int(math.ceil(2.0 * math.pi * r_out / process.roller_width_m)))
        for theta in np.arange(n_dir) * (2.0 * math.pi / n_dir):
            dr, dc = math.sin(theta), math.cos(theta)
            # Walk the material ray from the seed to the ply's boundary, in 1/8 links.
            t_r = np.inf if dr == 0 else ((rows - 1 - rs) / dr if dr > 0 else -rs / dr)
            t_c = np.inf if dc == 0 else ((cols - 1 - cs) / dc if dc > 0 else -cs / dc)
            t_max = float(min(t_r, t_c))
            t = np.linspace(0.0, t_max, max(2, int(t_max * 8) + 1))
            rr, cc = rs + t * dr, cs + t * dc
            g = _bilinear_grid(geodesic_m, rr, cc)
            if g[-1] <= r_in + 0.5 * drape.link_m:
                continue  # the band does not reach this far in this direction
            t_in = float(np.interp(r_in, g, t)) if r_in > 0 else 0.0
            t_out = float(np.interp(r_out, g, t)) if r_out < g[-1] else t_max
            if t_out - t_in < 0.5:
                continue
            ends = _bilinear_grid(nodes_s, np.array([rs + t_in * dr, rs + t_out * dr]),
                                  np.array([cs + t_in * dc, cs + t_out * dc]))
            ends = surface.project_surface(ends)
            curve = geodesic(surface, ends[0], ends[1], process.waypoint_spacing_m)
            pos, rot = frames_along(surface, curve)
            paths.append(DrapePath(s, pos, rot))
    return tuple(paths)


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
