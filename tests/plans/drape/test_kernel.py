"""The compiled evaluation the solver uses is the model of particles.py, term for term."""

from __future__ import annotations

import numpy as np
import pytest

from plans.drape.particles import PlyModel
from plans.drape.solver import DrapeSolver
from plans.material import Material


def crumpled(model: PlyModel, seed: int, amp: float) -> np.ndarray:
    """A rest ply bent into a fold and shaken: compressed and stretched links, sharp hinges."""
    rng = np.random.default_rng(seed)
    x = model.rest_positions()
    x[..., 2] = 0.3 * np.abs(x[..., 0] - x[..., 0].mean())  # a V fold along the columns
    return x + amp * model.link_m * rng.normal(size=x.shape)


@pytest.mark.parametrize("amp", [0.05, 0.4])
def test_kernel_matches_the_reference_model(amp):
    # amp 0.4 puts hinges past the bending fit's linear continuation and compresses links.
    model = PlyModel(6, 7, 0.02, Material())
    x = crumpled(model, 3, amp)
    fixed = np.zeros(model.shape, bool)
    fixed[0, :3] = True
    solver = DrapeSolver(model)
    plan = solver._plan(fixed.reshape(-1))
    xf = x.reshape(-1, 3)
    parts_ref, g_ref, blocks = model._evaluate(xf, plan.terms, order=3)
    parts, g, data, clamp = solver._kern(plan, xf, 2, full=True)
    assert np.allclose(parts, parts_ref, rtol=1e-12, atol=1e-15)
    assert np.allclose(g, g_ref, rtol=1e-12, atol=1e-12 * np.abs(g_ref).max())
    vals = np.concatenate([b.ravel() for b in blocks[:3]])
    data_ref = np.bincount(plan.pos, weights=vals, minlength=plan.nnz + 1)[: plan.nnz]
    scale = np.abs(data_ref).max()
    assert np.allclose(data, data_ref, rtol=1e-11, atol=1e-12 * scale)
    fix = blocks[3].ravel()
    clamp_ref = np.bincount(plan.pos[: fix.size], weights=fix, minlength=plan.nnz + 1)
    assert np.abs(clamp_ref).max() > 0  # some link is compressed: the clamp is exercised
    assert np.allclose(clamp, clamp_ref[: plan.nnz], rtol=1e-11, atol=1e-12 * scale)
    # what the solver factorises: only the band's upper triangle, and exactly that of the whole
    _, _, data_u, clamp_u = solver._kern(plan, xf, 2)
    assert np.array_equal(data_u[plan.band_sel], data[plan.band_sel])
    assert np.array_equal(clamp_u[plan.band_sel], clamp[plan.band_sel])
    assert np.count_nonzero(data_u) < 0.6 * np.count_nonzero(data)
    # energy only and gradient only agree with the full evaluation
    assert solver._kern(plan, xf, 0)[0] == pytest.approx(parts, rel=1e-14)
    assert np.array_equal(solver._kern(plan, xf, 1)[1], g)


def test_solver_gradient_and_breakdown_cover_the_whole_ply():
    model = PlyModel(5, 8, 0.015, Material())
    x = crumpled(model, 7, 0.1)
    solver = DrapeSolver(model)
    assert np.allclose(solver.gradient(x), model.gradient(x), rtol=1e-12, atol=1e-12)
    ref = model.energy_breakdown(x)
    got = solver._breakdown(x.reshape(-1, 3))
    for name in ("spring_j", "shear_j", "bending_j", "gravity_j"):
        assert getattr(got, name) == pytest.approx(getattr(ref, name), rel=1e-12, abs=1e-18)


def test_a_pinched_state_gives_the_reference_non_finite_values_not_an_exception():
    model = PlyModel(3, 3, 0.02, Material())
    x = model.rest_positions()
    x[0, 1] = x[0, 0]  # two particles pinched into one: a zero-length link
    fixed = np.zeros(model.shape, bool)
    fixed[0, 0] = True
    solver = DrapeSolver(model)
    plan = solver._plan(fixed.reshape(-1))
    xf = x.reshape(-1, 3)
    with np.errstate(all="ignore"):
        ref = sum(model._evaluate(xf, plan.terms, order=0)[0])
        got = sum(solver._kern(plan, xf, 0)[0])
    assert not np.isfinite(ref) and not np.isfinite(got)
