"""The stack of a laminate: the surface ply k is draped on, the mold offset by the plies below.

A mold's top is a height field over a solid; the plies below fill a layer of thickness ``T``
over it. The top of that layer is the top of the solid dilated by a ball of radius ``T``,
resampled on a grid and interpolated like a mesh mold's top. Nothing here drapes or plans.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from plans.surface import GridHeightField, HeightField, Rect, Surface

#: Grid step of an offset skin, m (at least; a large mold gets at most 1000 samples a side),
#: and of the offset solid's top, which only clearances read.
OFFSET_STEP_M = 0.001
SOLID_STEP_M = 0.002
#: Rings of the stencil of caps (see :func:`dilate_height_field`).
STENCIL_RINGS = 3
_FIXED_POINT_ITERATIONS = 30
_REFINEMENTS = 6
_MOVES = 6  # moves of the pattern search at each step length


def _stencil(radius: float, rings: int) -> np.ndarray:
    """Offsets ``(k, 2)`` on ``rings`` concentric rings in the disk of ``radius``, centre first."""
    pts = [np.zeros((1, 2))]
    for i in range(1, rings + 1):
        n = 6 * i
        a = 2.0 * np.pi * (np.arange(n) + 0.5 * (i % 2)) / n
        pts.append(radius * i / rings * np.column_stack([np.cos(a), np.sin(a)]))
    return np.concatenate(pts)


def dilate_height_field(
    field: HeightField,
    u: np.ndarray,
    v: np.ndarray,
    thickness_m: float,
    on: Rect | None = None,
    rings: int = STENCIL_RINGS,
) -> np.ndarray:
    """Return the top of the solid under ``field`` dilated by a ball, at points ``(u, v)``.

    The solid is every column below the height field (the table, height 0, outside ``on``
    if given), so the top of its dilation by a ball of radius ``t`` is the highest of the
    caps ``h(q) + sqrt(t^2 - |p - q|^2)`` of the balls centred on its top at ``q`` within
    ``t`` of ``p``. Two candidates are taken, both such caps (so the result never lies above
    the exact top): the foot of the normal through ``p``, found by the fixed point
    ``q = p - t n_uv(q)``, which is the exact answer wherever the skin is smooth with no
    concave radius under ``t`` (the normal offset does not fold there), and the best of a
    stencil of caps on ``rings`` rings, refined by a pattern search about it to 1/64 of the
    stencil's spacing, which holds the creases the offset of a tighter concave region or of
    a step has.

    Args:
        field: The height field.
        u: First coordinates of the points, m.
        v: Second coordinates, of the same shape, m.
        thickness_m: Ball radius, m (> 0).
        on: Where the solid stands; outside it the top is the table (0).
        rings: Rings of the stencil.

    Returns:
        Heights of the same shape as ``u``, m.
    """
    t = float(thickness_m)
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)

    def top(uq: np.ndarray, vq: np.ndarray):
        w, wu, wv = field.eval(uq, vq)
        if on is None:
            return w, wu, wv
        inside = on.contains(uq, vq)
        return np.where(inside, w, 0.0), np.where(inside, wu, 0.0), np.where(inside, wv, 0.0)

    def cap(qu: np.ndarray, qv: np.ndarray, w: np.ndarray) -> np.ndarray:
        r2 = (qu - u) ** 2 + (qv - v) ** 2
        return np.where(r2 <= t * t, w + np.sqrt(np.maximum(t * t - r2, 0.0)), -np.inf)

    qu, qv = u.ravel().copy(), v.ravel().copy()
    pu, pv = u.ravel(), v.ravel()
    active = np.arange(qu.size)
    for _ in range(_FIXED_POINT_ITERATIONS):
        _, wu, wv = top(qu[active], qv[active])
        s = np.sqrt(1.0 + wu * wu + wv * wv)
        nu, nv = pu[active] + t * wu / s, pv[active] + t * wv / s
        moved = np.maximum(np.abs(nu - qu[active]), np.abs(nv - qv[active]))
        qu[active], qv[active] = nu, nv
        active = active[moved >= 1e-12]  # only the points still moving are iterated
        if not active.size:
            break
    qu, qv = qu.reshape(u.shape), qv.reshape(u.shape)
    fixed = cap(qu, qv, top(qu, qv)[0])
    best = np.full(u.shape, -np.inf)
    bu, bv = np.zeros(u.shape), np.zeros(u.shape)
    for du, dv in _stencil(t, rings):
        w = top(u + du, v + dv)[0] + math.sqrt(max(t * t - du * du - dv * dv, 0.0))
        better = w > best
        best, bu, bv = np.where(better, w, best), np.where(better, du, bu), np.where(better, dv, bv)
    # A pattern search about the best of the stencil, halving its step, where the stencil
    # beat the normal's foot (beside a step or a crease: elsewhere the foot is the answer).
    sel = np.flatnonzero(best.ravel() > fixed.ravel() + 1e-12)
    if sel.size:
        pu, pv = u.ravel()[sel], v.ravel()[sel]
        b, cu, cv = best.ravel()[sel], bu.ravel()[sel], bv.ravel()[sel]
        h = t / rings
        for level in range(_REFINEMENTS * _MOVES):
            if level % _MOVES == 0:
                h *= 0.5
            ou, ov = cu.copy(), cv.copy()
            for a in np.arange(8) * (np.pi / 4):
                du, dv = ou + h * math.cos(a), ov + h * math.sin(a)
                r2 = du * du + dv * dv
                w = top(pu + du, pv + dv)[0] + np.sqrt(np.maximum(t * t - r2, 0.0))
                better = (w > b) & (r2 <= t * t)
                b, cu, cv = (
                    np.where(better, w, b),
                    np.where(better, du, cu),
                    np.where(better, dv, cv),
                )
        best = best.copy().ravel()
        best[sel] = b
        best = best.reshape(u.shape)
    best = np.maximum(best, fixed)
    return best


def _grid(rect: Rect, step: float) -> tuple[np.ndarray, np.ndarray]:
    nu = int(math.ceil((rect.u_max - rect.u_min) / step - 1e-9)) + 1
    nv = int(math.ceil((rect.v_max - rect.v_min) / step - 1e-9)) + 1
    return rect.u_min + step * np.arange(nu), rect.v_min + step * np.arange(nv)


def offset_field(
    field: HeightField, rect: Rect, thickness_m: float, step_m: float, on: Rect | None = None
) -> GridHeightField:
    """The dilated top of ``field`` over ``rect`` as a bicubic spline on a grid of ``step_m``."""
    us, vs = _grid(rect, step_m)
    gu, gv = np.meshgrid(us, vs)  # (nv, nu), as GridHeightField wants
    w = dilate_height_field(field, gu, gv, thickness_m, on)
    return GridHeightField(float(us[0]), float(vs[0]), step_m, w)


def offset_mold(mold, thickness_m: float, step_m: float | None = None):
    """Return the mold offset by ``thickness_m`` along its normals: the stack's top.

    The solid's top (mold frame) and the drapable skin (its surface frame, which differs for
    a mold with a vertical face) are each dilated (:func:`dilate_height_field`) and sampled
    on a grid of ``step_m`` (default :data:`OFFSET_STEP_M`, coarser for a mold over 1 m; the
    solid's at least :data:`SOLID_STEP_M`); the footprint, flange and drapable area stay the
    mold's. ``thickness_m <= 0`` returns the
    mold itself.

    Args:
        mold: A :class:`plans.mold.Mold`.
        thickness_m: Thickness of the plies below, m.
        step_m: Grid step, m.
    """
    if thickness_m <= 0.0:
        return mold
    fp = mold.footprint
    size = max(fp.u_max - fp.u_min, fp.v_max - fp.v_min)
    if step_m is None:
        step_m = max(OFFSET_STEP_M, size / 1000.0)
    solid = offset_field(mold.solid, fp, thickness_m, max(step_m, SOLID_STEP_M), on=fp)
    s = mold.surface
    # The skin on a grid of its own over the drapable area only: a spline through the
    # solid's grid rings for millimetres inside a step of the mold (the profile ends of A
    # and B), and outside the drapable area the drape needs the skin only clamped.
    skin = offset_field(s.field, s.drapable, thickness_m, step_m)
    return dataclasses.replace(
        mold,
        description=f"{mold.description}, offset {thickness_m * 1e3:.3g} mm (plies below)",
        solid=solid,
        surface=Surface(skin, s.drapable, s.R_mold_surface),
        height_m=mold.height_m + thickness_m,
        _mesh=None,
        _fields={},
    )


__all__ = ["dilate_height_field", "offset_field", "offset_mold"]
