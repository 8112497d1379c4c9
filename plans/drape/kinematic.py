"""Kinematic ("fishnet") drape of a woven ply onto a mold: the fully draped state.

A pin-jointed net of inextensible links is laid from a seed node along two geodesic
generators (the fibre directions), then filled cell by cell: each new node is the point on
the mold at one link length from its two known neighbours. This replaces the external drape
simulator the paper used; it knows nothing of grasping or robots.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from plans.errors import InfeasibleError
from plans.surface import Surface

log = logging.getLogger(__name__)

# A root of the surface along a circle is searched between -LIMIT and +LIMIT rad around the
# "straight-ahead" point; beyond about 90 degrees the net would fold back on itself.
_LIMIT = 0.49 * math.pi
_SAMPLES = 97
_BISECTIONS = 48


@dataclass(frozen=True)
class KinematicDrape:
    """A ply draped onto a mold by the fishnet algorithm.

    Node ``[r, c]`` is row ``r`` (along the ply's length, material y) and column ``c``
    (across its width, material x, the warp direction).

    Attributes:
        nodes: Node positions in the mold frame, shape ``(rows, cols, 3)``, m.
        link_m: Undeformed link length, m.
        seed_node: ``(row, col)`` of the node placed on the seed point.
        fiber_angle_rad: Angle of the warp from the mold's x axis (in the surface frame), rad.
        shear: Signed shear per cell, shape ``(rows - 1, cols - 1)``, rad: 90 degrees minus the
            angle between the cell's warp and weft edges, averaged over its four corners.
    """

    nodes: np.ndarray
    link_m: float
    seed_node: tuple[int, int]
    fiber_angle_rad: float
    shear: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the net."""
        return self.nodes.shape[:2]  # type: ignore[return-value]

    def link_errors(self) -> np.ndarray:
        """Relative length change of every link, flattened (warp links then weft links)."""
        warp = np.linalg.norm(np.diff(self.nodes, axis=1), axis=-1).ravel()
        weft = np.linalg.norm(np.diff(self.nodes, axis=0), axis=-1).ravel()
        return np.concatenate([warp, weft]) / self.link_m - 1.0


def cell_shear(nodes: np.ndarray) -> np.ndarray:
    """Return the signed shear (rad) of each cell of a net ``(rows, cols, 3)``.

    At each corner the warp edge (+column direction) and the weft edge (+row direction) of the
    cell through that corner are taken; the corner's shear is pi/2 minus the angle between
    them, and the cell's shear is the mean over its four corners.
    """
    warp = np.diff(nodes, axis=1)  # (rows, cols - 1, 3): node [r, c] -> [r, c + 1]
    weft = np.diff(nodes, axis=0)  # (rows - 1, cols, 3): node [r, c] -> [r + 1, c]
    pairs = (
        (warp[:-1, :], weft[:, :-1]),  # corner [r, c]
        (warp[:-1, :], weft[:, 1:]),  # corner [r, c + 1]
        (warp[1:, :], weft[:, :-1]),  # corner [r + 1, c]
        (warp[1:, :], weft[:, 1:]),  # corner [r + 1, c + 1]
    )
    total = np.zeros(weft[:, :-1].shape[:2])
    for a, b in pairs:
        cos = np.einsum("...i,...i", a, b) / (
            np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
        )
        total += 0.5 * np.pi - np.arccos(np.clip(cos, -1.0, 1.0))
    return total / 4.0


def _nearest_roots(
    residual: Callable[[np.ndarray], np.ndarray], m: int
) -> tuple[np.ndarray, np.ndarray]:
    """Find, for m independent 1-D problems, the root of ``residual`` nearest to 0.

    Args:
        residual: Maps angles ``(m, k)`` to residuals ``(m, k)``.
        m: Number of problems.

    Returns:
        ``(theta (m,), found (m,))``. Sampling brackets every sign change on
        ``[-_LIMIT, _LIMIT]``; the bracket nearest 0 is then bisected, which is slower than
        Newton but never jumps to a far root on a tight fillet.
    """
    grid = np.linspace(-_LIMIT, _LIMIT, _SAMPLES)
    vals = residual(np.broadcast_to(grid, (m, _SAMPLES)))
    change = (vals[:, :-1] * vals[:, 1:]) <= 0.0
    mid = 0.5 * (grid[:-1] + grid[1:])
    score = np.where(change, np.abs(mid)[None, :], np.inf)
    k = np.argmin(score, axis=1)
    found = np.isfinite(score[np.arange(m), k])
    lo = grid[k].copy()
    hi = grid[k + 1].copy()
    f_lo = vals[np.arange(m), k]
    for _ in range(_BISECTIONS):
        c = 0.5 * (lo + hi)
        f_c = residual(c[:, None])[:, 0]
        left = (f_lo * f_c) <= 0.0
        hi = np.where(left, c, hi)
        lo = np.where(left, lo, c)
        f_lo = np.where(left, f_lo, f_c)
    return 0.5 * (lo + hi), found


def _circle_residual(
    surface: Surface, centre: np.ndarray, e1: np.ndarray, e2: np.ndarray, radius: np.ndarray
) -> Callable[[np.ndarray], np.ndarray]:
    """Height of circle points above the surface, for angles ``(m, k)``."""

    def res(theta: np.ndarray) -> np.ndarray:
        c, s = np.cos(theta)[..., None], np.sin(theta)[..., None]
        p = centre[:, None, :] + radius[:, None, None] * (c * e1[:, None, :] + s * e2[:, None, :])
        w, _, _ = surface.field.eval(p[..., 0], p[..., 1])
        return p[..., 2] - w

    return res


def _circle_point(centre, e1, e2, radius, theta) -> np.ndarray:
    return centre + radius[:, None] * (np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def drape_net(
    surface: Surface,
    seed_uv: tuple[float, float],
    rows: int,
    cols: int,
    link_m: float,
    fiber_angle_rad: float = 0.0,
    seed_node: tuple[int, int] | None = None,
) -> KinematicDrape:
    """Drape a ``rows x cols`` net of link ``link_m`` onto ``surface`` from ``seed_uv``.

    Args:
        surface: The drapable skin.
        seed_uv: Seed point in surface coordinates (m); the seed node lands on the skin there.
        rows: Nodes along the ply's length.
        cols: Nodes across the ply's width.
        link_m: Link length, m.
        fiber_angle_rad: Warp direction, measured from the surface frame's u axis about w.
        seed_node: The node placed on the seed; the ply's centre node by default.

    Raises:
        InfeasibleError: a node cannot be placed (the net would have to stretch or fold).
    """
    if rows < 2 or cols < 2:
        raise InfeasibleError("a ply needs at least 2 x 2 nodes")
    rs, cs = seed_node if seed_node is not None else ((rows - 1) // 2, (cols - 1) // 2)
    L = float(link_m)
    P = np.full((rows, cols, 3), np.nan)
    u0, v0 = float(seed_uv[0]), float(seed_uv[1])
    P[rs, cs] = surface.point(np.array(u0), np.array(v0))
    n0 = surface.normal_surface(np.array([u0]), np.array([v0]))[0]
    _, wu, wv = surface.field.eval(np.array([u0]), np.array([v0]))
    du, dv = math.cos(fiber_angle_rad), math.sin(fiber_angle_rad)
    t_warp = _unit(np.array([du, dv, wu[0] * du + wv[0] * dv]))
    # The weft starts square to the warp in the tangent plane: no shear at the seed.
    t_weft = np.cross(n0, t_warp)

    # --- generators: four geodesic chains out of the seed, stepped together --------------
    chains = [  # (direction at seed, row step, col step, number of steps)
        (t_warp, 0, 1, cols - 1 - cs),
        (-t_warp, 0, -1, cs),
        (t_weft, 1, 0, rows - 1 - rs),
        (-t_weft, -1, 0, rs),
    ]
    chains = [ch for ch in chains if ch[3] > 0]
    if chains:
        direction = np.array([ch[0] for ch in chains])
        prev = np.repeat(P[rs, cs][None, :], len(chains), axis=0)
        steps = np.array([ch[3] for ch in chains])
        for k in range(1, int(steps.max()) + 1):
            live = steps >= k
            idx = np.flatnonzero(live)
            p = prev[idx]
            n = surface.normal_surface(p[:, 0], p[:, 1])
            d = direction[idx]
            t = _unit(d - np.einsum("ij,ij->i", d, n)[:, None] * n)
            radius = np.full(len(idx), L)
            theta, found = _nearest_roots(_circle_residual(surface, p, t, n, radius), len(idx))
            new = _circle_point(p, t, n, radius, theta)
            for j, ci in enumerate(idx):
                _, dr, dc, _ = chains[ci]
                r, c = rs + dr * k, cs + dc * k
                if not found[j]:
                    raise InfeasibleError(
                        f"drape failed on the fibre generator at node (row {r}, col {c}): "
                        "no point of the mold lies one link ahead; the mold is too sharp for "
                        f"a {L * 1e3:.1f} mm link - use a shorter link_mm"
                    )
                P[r, c] = new[j]
            direction[idx] = _unit(new - p)
            prev[idx] = new

    # --- fill: every node off the generators, front by front (|dr| + |dc| = level) ---------
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    off_axis = (rr != rs) & (cc != cs)
    level = np.abs(rr - rs) + np.abs(cc - cs)
    for lv in range(2, int(level.max()) + 1 if off_axis.any() else 0):
        sel = off_axis & (level == lv)
        if not sel.any():
            continue
        r, c = rr[sel], cc[sel]
        sr, sc = np.sign(r - rs), np.sign(c - cs)
        A = P[r - sr, c]
        B = P[r, c - sc]
        D = P[r - sr, c - sc]
        ab = B - A
        dist = np.linalg.norm(ab, axis=1)
        rho2 = L * L - 0.25 * dist * dist
        if (rho2 <= 0).any():
            k = int(np.flatnonzero(rho2 <= 0)[0])
            raise InfeasibleError(
                f"drape failed at node (row {r[k]}, col {c[k]}): its neighbours are "
                f"{dist[k] * 1e3:.1f} mm apart, more than two links; the ply would have to "
                "stretch here (over-sheared) - try another seed_mm or fiber_angle_deg"
            )
        e = ab / dist[:, None]
        M = 0.5 * (A + B)
        md = M - D
        u = _unit(md - np.einsum("ij,ij->i", md, e)[:, None] * e)
        v = np.cross(e, u)
        n_m = surface.normal_surface(M[:, 0], M[:, 1])
        v *= (
            np.sign(np.einsum("ij,ij->i", v, n_m))[:, None]
            + (np.einsum("ij,ij->i", v, n_m) == 0)[:, None]
        )
        rho = np.sqrt(rho2)
        theta, found = _nearest_roots(_circle_residual(surface, M, u, v, rho), len(r))
        if not found.all():
            k = int(np.flatnonzero(~found)[0])
            raise InfeasibleError(
                f"drape failed at node (row {r[k]}, col {c[k]}): no point of the mold lies "
                "one link from both neighbours (the ply would fold) - try another seed_mm, "
                "fiber_angle_deg or a shorter link_mm"
            )
        P[r, c] = _circle_point(M, u, v, rho, theta)

    nodes = surface.to_mold(P)
    return KinematicDrape(
        nodes=nodes,
        link_m=L,
        seed_node=(int(rs), int(cs)),
        fiber_angle_rad=float(fiber_angle_rad),
        shear=cell_shear(nodes),
    )
