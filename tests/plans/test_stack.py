"""The stack surface: the mold offset by the plies below, exact where the answer is known."""

import math

import numpy as np
import pytest

from plans.drape.result import drape_job
from plans.job import parse_job
from plans.mold import builtin
from plans.stack import dilate_height_field, offset_field, offset_mold
from plans.surface import AnalyticHeightField, Rect

T = 0.002


def plane(a: float) -> AnalyticHeightField:
    return AnalyticHeightField(lambda x, y: (0.05 + a * x, np.full_like(x, a), 0.0 * y))


def groove(radius: float, half_angle: float = math.radians(45)) -> AnalyticHeightField:
    """A V groove along y, its flanks at ``half_angle`` from flat, a fillet of ``radius``."""
    ta, ca = math.tan(half_angle), math.cos(half_angle)
    zc, x0 = radius / ca, radius * math.sin(half_angle)

    def fn(x, y):
        arc = np.abs(x) < x0
        root = np.sqrt(np.maximum(radius**2 - x * x, 1e-30))
        z = np.where(arc, zc - root, np.abs(x) * ta)
        return 0.05 + z, np.where(arc, x / root, np.sign(x) * ta), 0.0 * y

    return AnalyticHeightField(fn)


def groove_offset(radius: float, t: float, x: np.ndarray, half_angle: float = math.pi / 4):
    """The exact top of the groove's dilation: flanks moved out, the fillet radius less t."""
    ta, ca = math.tan(half_angle), math.cos(half_angle)
    flank = np.abs(x) * ta + t / ca
    if radius <= t:
        return 0.05 + flank  # a crease where the flanks' offsets meet
    arc = radius / ca - np.sqrt(np.maximum((radius - t) ** 2 - x * x, 0.0))
    return 0.05 + np.where(np.abs(x) < (radius - t) * math.sin(half_angle), arc, flank)


def test_a_tilted_plane_moves_out_by_the_thickness_along_its_normal():
    a = 0.7
    x = np.linspace(-0.05, 0.05, 101)
    w = dilate_height_field(plane(a), x, 0 * x, T)
    np.testing.assert_allclose(w, 0.05 + a * x + T * math.sqrt(1 + a * a), atol=1e-9)


@pytest.mark.parametrize("radius, t", [(0.005, 0.002), (0.002, 0.002), (0.001, 0.00375),
                                       (0.0, 0.001)])  # fmt: skip
def test_a_tight_concave_groove_is_never_overstated_and_close(radius, t):
    """A lower bound of the exact top everywhere; within 1.5 % of the thickness at a crease."""
    x = np.linspace(-0.01, 0.01, 2001)
    exact = groove_offset(radius, t, x)
    w = dilate_height_field(groove(radius), x, 0 * x, t)
    assert np.all(w <= exact + 1e-12)
    assert np.abs(w - exact).max() <= 0.015 * t
    # Sampled on the 1 mm grid of an offset mold, the crease is rounded off by at most 0.25 mm.
    g = offset_field(groove(radius), Rect(-0.03, 0.03, -0.005, 0.005), t, 0.001)
    assert np.abs(g.eval(x, 0 * x)[0] - exact).max() <= 0.25e-3


def test_a_step_of_the_mold_is_rounded_by_the_ball():
    """Beside a 20 mm step the top is the ball rolled over its edge."""
    step = AnalyticHeightField(lambda x, y: (np.where(x < 0, 0.07, 0.05), 0 * x, 0 * y))
    x = np.linspace(0.0, 0.004, 41)
    x = x[(x < 0.98 * T) | (x > T)]  # the gaps of the outer ring may miss the very edge
    w = dilate_height_field(step, x, 0 * x, T)
    exact = np.maximum(0.05 + T, np.where(x <= T, 0.07 + np.sqrt(np.maximum(T * T - x * x, 0)), 0))
    assert np.all(w <= exact + 1e-12) and np.abs(w - exact).max() <= 0.015 * T


def test_offset_mold_d_lies_at_the_thickness_from_the_bare_skin():
    mold = builtin("D")
    stack = offset_mold(mold, T)
    assert offset_mold(mold, 0.0) is mold
    assert stack.footprint == mold.footprint and stack.surface.drapable == mold.surface.drapable
    assert stack.height_m == pytest.approx(mold.height_m + T)
    d = stack.surface.drapable
    rng = np.random.default_rng(1)
    u, v = rng.uniform(d.u_min, d.u_max, 2000), rng.uniform(d.v_min, d.v_max, 2000)
    p = stack.surface.point(u, v)
    np.testing.assert_allclose(mold.surface.distance_mold(p), T, atol=1e-5)


def test_the_second_ply_of_a_stack_lies_on_the_first_ones_offset():
    job = parse_job(
        "mold: {builtin: D}\nply: {width_mm: 150, length_mm: 150, link_mm: 15}\n"
        "plies:\n  - {thickness_mm: 2}\n  - {fiber_angle_deg: 30}\n"
    )
    mold = builtin("D")
    stack, second = drape_job(job.ply_job(1))
    nodes = second.drape.nodes.reshape(-1, 3)
    # Distance to the bare mold's skin: the first ply's thickness, within 0.5 mm.
    dist = mold.surface.distance_mold(nodes)
    assert np.abs(dist - 0.002).max() <= 0.5e-3
    _, first = drape_job(job.ply_job(0))
    assert np.abs(mold.surface.distance_mold(first.drape.nodes.reshape(-1, 3))).max() < 1e-4
