"""Laminates: the plies of a job on their stack, each ply's seed, and whether its outline fits.

What is the same for every engine that plans the plies (one process, a pool, a cluster) lives
here: the per-ply seeds and the fit check. Planning a ply is ``layup plan``'s own work.
"""

from __future__ import annotations

import numpy as np

from plans.errors import InfeasibleError, JobError
from plans.job import Job, LaminatePly, PlySpec


def ply_seed(seed: int, k: int, attempt: int = 0) -> int:
    """The random seed of ply ``k`` of a laminate planned with ``seed``.

    Drawn from one seed sequence per ply (and per attempt, when a ply's first seed finds no
    plan), so a ply's plan depends on the job's seed and its index only, never on which
    worker planned it or in what order.
    """
    key = [int(seed), int(k)] + ([int(attempt)] if attempt else [])
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def outline_mask(ply: PlySpec, outline: tuple[tuple[float, float], ...] | None) -> np.ndarray:
    """Return which nodes ``(rows, cols)`` of a ply's net lie in its outline (all: a rectangle).

    The net's centre node sits on the seed; node ``[r, c]`` is at ``(c - cs, r - rs)`` links
    along the warp and the weft, turned by the fibre angle into the flat pattern's axes.
    """
    rows, cols = ply.rows, ply.cols
    if outline is None:
        return np.ones((rows, cols), dtype=bool)
    rs, cs = (rows - 1) // 2, (cols - 1) // 2
    r, c = np.mgrid[0:rows, 0:cols]
    a, b = (c - cs) * ply.link_m, (r - rs) * ply.link_m
    ca, sa = np.cos(ply.fiber_angle_rad), np.sin(ply.fiber_angle_rad)
    x, y = a * ca - b * sa, a * sa + b * ca
    poly = np.asarray(outline, dtype=float)
    inside = np.zeros((rows, cols), dtype=bool)
    tol = 1e-9
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        # Even-odd rule, with nodes on an edge counted in.
        crosses = ((y0 > y) != (y1 > y)) & (
            x < x0 + (y - y0) * (x1 - x0) / np.where(y1 != y0, y1 - y0, 1.0)
        )
        inside ^= crosses
        seg = np.array([x1 - x0, y1 - y0])
        length2 = float(seg @ seg)
        t = np.clip(((x - x0) * seg[0] + (y - y0) * seg[1]) / max(length2, 1e-30), 0.0, 1.0)
        on_edge = np.hypot(x - (x0 + t * seg[0]), y - (y0 + t * seg[1])) < 1e-6 + tol
        inside |= on_edge
    return inside


def check_ply_fits(job: Job, k: int, mold=None) -> dict:
    """Drape ply ``k`` of a laminate on its stack and check its outline lands on the mold.

    Only the net's nodes inside the outline count: a polygon's covering net may overhang.

    Args:
        job: The laminate job.
        k: The ply (from 0).
        mold: Ply ``k``'s stack (the offset mold), if already loaded.

    Returns:
        ``{"index", "nodes", "offset_m"}``: the nodes inside the outline and the stack height.

    Raises:
        JobError: the outline does not fit the drapable area of its stack (names the ply's
            key and line), or its net cannot be draped there.
    """
    from plans.drape.kinematic import drape_net
    from plans.drape.result import resolve_seed

    lp: LaminatePly = job.plies[k]
    pj = job.ply_job(k)
    if mold is None:
        mold = pj.mold.load()
    ply = pj.ply
    mask = outline_mask(ply, lp.outline_xy)
    what = "outline" if lp.outline_xy is not None else "rectangle"
    size = f"{ply.width_m * 1e3:.0f} x {ply.length_m * 1e3:.0f} mm"
    if lp.outline_xy is not None:
        size = f"on a net of {size}"
    try:
        seed_uv = resolve_seed(mold, job.seed_xy)
        drape = drape_net(
            mold.surface, seed_uv, ply.rows, ply.cols, ply.link_m, ply.fiber_angle_rad
        )
    except InfeasibleError as exc:
        raise JobError(
            f"{lp.where}: ply {k + 1}'s {what} cannot be draped on its stack: {exc}"
        ) from None
    s = mold.surface
    p_s = s.to_surface(drape.nodes)
    rect = s.drapable
    off = mask & ~rect.contains(p_s[..., 0], p_s[..., 1], tol=1e-6)
    if off.any():
        over = np.maximum.reduce(
            [
                rect.u_min - p_s[..., 0],
                p_s[..., 0] - rect.u_max,
                rect.v_min - p_s[..., 1],
                p_s[..., 1] - rect.v_max,
            ]  # fmt: skip
        )
        worst = float(over[off].max())
        angle = np.degrees(ply.fiber_angle_rad)
        raise JobError(
            f"{lp.where}: ply {k + 1}'s {what} ({size} at {angle:g} deg) does not fit the "
            f"drapable area of mold '{mold.name}': {int(off.sum())} of its nodes land off it, "
            f"up to {worst * 1e3:.1f} mm; make the ply smaller or move drape.seed_mm"
        )
    return {"index": k, "nodes": int(mask.sum()), "offset_m": job.stack_offset_m(k)}


__all__ = ["check_ply_fits", "outline_mask", "ply_seed"]
