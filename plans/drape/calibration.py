"""Bending calibration of the particle model against a simulated cantilever bending-length test.

Finds the bending-energy scale that gives a strip a target ASTM D1388 bending length.
Simulation only: no lab data, no I/O, and it never changes the default material itself.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from plans.drape.particles import PlyModel
from plans.drape.solver import DrapeSolver, SolveOptions
from plans.errors import InfeasibleError
from plans.material import Material

ASTM_D1388_ANGLE_RAD = math.radians(41.5)


def _strip(material: Material, overhang_m: float, link_m: float | None, width_m: float):
    link = material.fit_link_length_m / 5.0 if link_m is None else float(link_m)
    n_over = max(2, int(math.ceil(overhang_m / link - 1e-9)))
    link = overhang_m / n_over
    rows = max(2, int(round(width_m / link)) + 1)
    model = PlyModel(rows, n_over + 2, link, material)
    fixed = np.zeros(model.shape, bool)
    # Two clamped columns hold the strip flat on the platform; the edge is column 1.
    fixed[:, :2] = True
    return model, fixed, model.rest_positions()


def cantilever_tip_angle(
    material: Material,
    overhang_m: float,
    *,
    link_m: float | None = None,
    width_m: float = 0.025,
    warm: np.ndarray | None = None,
) -> tuple[float, np.ndarray]:
    """Angle below horizontal of the line from the platform edge to the tip of a cantilever.

    Args:
        material: Strip material.
        overhang_m: Length of strip beyond the edge, m.
        link_m: Mesh link length, m (rounded so the overhang is a whole number of links);
            a fifth of ``material.fit_link_length_m`` by default.
        width_m: Strip width, m (ASTM D1388: 25 mm).
        warm: Positions of a previous solve of the same strip, ``(rows, cols, 3)``.

    Returns:
        The angle (rad) and the solved positions ``(rows, cols, 3)``.

    Raises:
        InfeasibleError: If the solve does not converge.
    """
    model, fixed, targets = _strip(material, overhang_m, link_m, width_m)
    res = DrapeSolver(model, SolveOptions(max_iter=200)).solve(fixed, targets, warm=warm)
    if not res.converged:
        raise InfeasibleError(f"cantilever solve did not converge: {res.message}")
    tip = res.positions[:, -1].mean(axis=0)
    edge = res.positions[:, 1].mean(axis=0)
    return math.atan2(edge[2] - tip[2], tip[0] - edge[0]), res.positions


def bending_length(
    material: Material, *, link_m: float | None = None, width_m: float = 0.025
) -> float:
    """Simulated bending length ``c`` (m): half the overhang whose tip line is at 41.5 degrees.

    Args:
        material: Strip material.
        link_m: Mesh link length of the simulated strip, m (see :func:`cantilever_tip_angle`).
        width_m: Strip width, m.
    """
    lo, hi = 0.01, 0.6
    f_lo = cantilever_tip_angle(material, lo, link_m=link_m, width_m=width_m)[0]
    f_hi = cantilever_tip_angle(material, hi, link_m=link_m, width_m=width_m)[0]
    target = ASTM_D1388_ANGLE_RAD
    if not f_lo < target < f_hi:
        raise InfeasibleError("bending length is outside 5 mm to 300 mm for this material")
    # Regula falsi in log(overhang) (Illinois variant): a dozen solves to 1e-4 relative.
    a, b, fa, fb = math.log(lo), math.log(hi), f_lo - target, f_hi - target
    side = 0
    for _ in range(60):
        m = (a * fb - b * fa) / (fb - fa)
        fm = cantilever_tip_angle(material, math.exp(m), link_m=link_m, width_m=width_m)[0]
        fm -= target
        if abs(fm) < 1e-5 or abs(b - a) < 1e-5:
            return math.exp(m) / 2.0
        if fm * fb > 0:
            b, fb = m, fm
            if side == -1:
                fa /= 2.0
            side = -1
        else:
            a, fa = m, fm
            if side == 1:
                fb /= 2.0
            side = 1
    return math.exp(m) / 2.0


def calibrate_bend_scale(
    material: Material,
    bending_length_m: float,
    *,
    link_m: float | None = None,
    width_m: float = 0.025,
) -> float:
    """Bending-energy scale (J per Eq. 5 unit) that gives ``material`` a bending length.

    The test (ASTM D1388, option A): a strip lies on a horizontal platform and is pushed over
    its edge until the line from the edge to the strip's tip makes 41.5 degrees with the
    horizontal; the overhang is then twice the bending length ``c``. For a linear elastic strip
    ``c = (G / w)**(1/3)`` with ``G`` the flexural rigidity per width and ``w`` the weight per
    area. The smoothed Eq. 5 is not linear, so the scale is found by simulating the test rather
    than by that formula; ``G = w c**3`` is the rigidity of the equivalent elastic strip.

    The strip of overhang ``2 * bending_length_m`` is solved for trial scales; its tip angle
    falls as the scale grows, and the scale is bisected in log until the angle is 41.5 degrees.

    Args:
        material: The material; every field but ``bend_energy_scale_j`` is kept.
        bending_length_m: Target cantilever bending length ``c``, m.
        link_m: Mesh link length of the simulated strip, m.
        width_m: Strip width, m.

    Returns:
        The scale for ``Material.bend_energy_scale_j``.
    """
    overhang = 2.0 * bending_length_m
    lo, hi = 1e-4, 1e3
    warm = None
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        trial = dataclasses.replace(material, bend_energy_scale_j=mid)
        angle, warm = cantilever_tip_angle(
            trial, overhang, link_m=link_m, width_m=width_m, warm=warm
        )
        if angle > ASTM_D1388_ANGLE_RAD:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.0 + 1e-6:
            break
    return math.sqrt(lo * hi)
