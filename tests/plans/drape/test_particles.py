"""Energy, gradient and Hessian of the particle ply model, checked by their properties."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plans.drape.particles import (
    PlyModel,
    bend_energy_of_cos,
    shear_energy_of_cos,
)
from plans.material import Material


class Plane:
    """Distance to the plane z = z0 (positive above): a stand-in mold."""

    def __init__(self, z0: float = 0.0) -> None:
        self.z0 = z0

    def distance(self, p_mold: np.ndarray) -> np.ndarray:
        return p_mold[:, 2] - self.z0


def perturbed(model: PlyModel, scale: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return model.rest_positions() + rng.normal(scale=scale, size=(*model.shape, 3))


def fd_gradient(model: PlyModel, x: np.ndarray, h: float = 1e-7) -> np.ndarray:
    flat = x.ravel()
    g = np.empty_like(flat)
    for k in range(flat.size):
        xp, xm = flat.copy(), flat.copy()
        xp[k] += h
        xm[k] -= h
        g[k] = (model.energy(xp.reshape(x.shape)) - model.energy(xm.reshape(x.shape))) / (2 * h)
    return g


def fd_hessian(model: PlyModel, x: np.ndarray, h: float = 1e-7) -> np.ndarray:
    flat = x.ravel()
    hs = np.empty((flat.size, flat.size))
    for k in range(flat.size):
        xp, xm = flat.copy(), flat.copy()
        xp[k] += h
        xm[k] -= h
        gp = model.gradient(xp.reshape(x.shape)).ravel()
        gm = model.gradient(xm.reshape(x.shape)).ravel()
        hs[:, k] = (gp - gm) / (2 * h)
    return hs


# Soft springs make shear and bending a visible share of the derivatives, so an error in them
# cannot hide behind the spring terms.
SOFT = Material(spring_k_n_m=0.05)


@pytest.mark.parametrize("material", [Material(), SOFT], ids=["default", "soft-springs"])
def test_gradient_matches_finite_differences(material):
    model = PlyModel(4, 5, 0.025, material)
    x = perturbed(model, 0.004)
    g = model.gradient(x).ravel()
    g_fd = fd_gradient(model, x)
    assert np.allclose(g, g_fd, rtol=1e-5, atol=1e-6 * np.abs(g).max())


@pytest.mark.parametrize("material", [Material(), SOFT], ids=["default", "soft-springs"])
def test_hessian_matches_finite_differences(material):
    model = PlyModel(4, 4, 0.02, material)
    x = perturbed(model, 0.003, seed=1)
    h = model.hessian(x).toarray()
    h_fd = fd_hessian(model, x)
    assert np.allclose(h, h.T, atol=1e-9 * np.abs(h).max())
    assert np.allclose(h, h_fd, rtol=1e-4, atol=1e-6 * np.abs(h).max())


def test_shear_and_bending_terms_alone_match_finite_differences():
    # No springs, no gravity: only the angle terms remain.
    material = Material(spring_k_n_m=1e-3)
    model = PlyModel(3, 4, 0.02, material, gravity_mps2=0.0)
    x = perturbed(model, 0.003, seed=2)
    g = model.gradient(x).ravel()
    assert np.allclose(g, fd_gradient(model, x), rtol=1e-5, atol=1e-7 * np.abs(g).max())
    h = model.hessian(x).toarray()
    assert np.allclose(h, fd_hessian(model, x), rtol=1e-4, atol=1e-7 * np.abs(h).max())


def test_scalar_energy_laws_have_consistent_derivatives():
    c = np.linspace(-0.9, 0.95, 41)
    h = 1e-6
    for fn in (
        lambda c: shear_energy_of_cos(c, 1.0, 9.132, 4.485),
        lambda c: bend_energy_of_cos(c, 1.0, 1.3, 0.05, 1.124e10, 15.34, 0.06109, 1.1386),
    ):
        e, d1, d2 = fn(c)
        assert np.allclose(d1, (fn(c + h)[0] - fn(c - h)[0]) / (2 * h), rtol=1e-5, atol=1e-9)
        assert np.allclose(d2, (fn(c + h)[1] - fn(c - h)[1]) / (2 * h), rtol=1e-4, atol=1e-7)


def test_shear_energy_is_symmetric_with_its_minimum_at_90_degrees():
    theta = np.linspace(0.3, math.pi - 0.3, 201)
    e = shear_energy_of_cos(np.cos(theta), 1.0, 9.132, 4.485)[0]
    assert np.allclose(e, e[::-1], rtol=1e-9, atol=1e-15)
    assert abs(theta[np.argmin(e)] - math.pi / 2) < 1e-9
    assert e.min() == pytest.approx(0.0, abs=1e-15)
    # For a planar parallelogram the four corners sum to the raw Eq. 4 fit over its corners.
    raw = 9.132 * (2 * np.exp(-4.485 * theta) + 2 * np.exp(-4.485 * (math.pi - theta)))
    assert np.allclose(4 * e, raw - 4 * 9.132 * math.exp(-4.485 * math.pi / 2), rtol=1e-9)


def test_bending_energy_is_smooth_and_zero_at_straight():
    e, d1, _ = bend_energy_of_cos(np.array([1.0]), 1.0, 1.0, 0.05, 1.124e10, 15.34, 0.06109, 1.1386)
    assert e[0] == pytest.approx(0.0, abs=1e-15)
    assert np.isfinite(d1[0])
    # Far from the kink the surrogate follows the fit, less the smoothing width.
    phi = np.array([0.4, 0.8])
    e = bend_energy_of_cos(np.cos(phi), 1.0, 1.0, 0.05, 1.124e10, 15.34, 0.06109, 1.1386)[0]
    psi = 2 * np.tan(phi / 2)
    phi_s = np.sqrt(psi**2 + 0.05**2) - 0.05

    def fit(t):
        return 1.124e10 * np.exp(-15.34 * t) + 0.06109 * np.exp(-1.1386 * t)

    assert np.allclose(e, fit(math.pi - phi_s) - fit(math.pi), rtol=1e-9)


def test_flat_ply_at_rest_feels_only_gravity():
    model = PlyModel(5, 6, 0.02)
    x = model.rest_positions()
    g = model.gradient(x)
    assert np.allclose(g[..., :2], 0.0, atol=1e-12)
    assert np.allclose(g[..., 2], model.particle_weight_n, atol=1e-12)
    parts = model.energy_breakdown(x)
    assert parts.deformation_j == pytest.approx(0.0, abs=1e-15)


def test_energy_is_invariant_under_rigid_motion_except_gravity():
    model = PlyModel(4, 5, 0.02, gravity_mps2=0.0)
    x = perturbed(model, 0.003, seed=3)
    a = 0.7
    rot = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    moved = x @ rot.T + np.array([0.1, -0.2, 0.3])
    assert model.energy(moved) == pytest.approx(model.energy(x), rel=1e-9)


def test_gravity_energy_and_mass():
    material = Material(areal_mass_kg_m2=0.4)
    model = PlyModel(3, 5, 0.05, material)
    area = 2 * 0.05 * 4 * 0.05
    assert model.particle_mass_kg * model.n == pytest.approx(0.4 * area)
    x = model.rest_positions()
    x[..., 2] = 0.2
    assert model.energy_breakdown(x).gravity_j == pytest.approx(0.4 * area * 9.81 * 0.2)


def test_bending_energy_per_area_does_not_depend_on_the_mesh():
    # A strip bent to a constant curvature: the same bending energy on a coarse and a fine mesh.
    def bent(link_m, rows, length=0.3, radius=0.2):
        cols = int(round(length / link_m)) + 1
        material = dataclasses.replace(Material(), shear_energy_scale_j=0.0)
        model = PlyModel(rows, cols, link_m, material)
        x = model.rest_positions()
        # Chords of length link_m on a circle, so the springs stay at rest.
        ang = 2 * np.arcsin(link_m / (2 * radius)) * np.arange(cols)
        x[..., 0] = radius * np.sin(ang)[None, :]
        x[..., 2] = radius * (1 - np.cos(ang))[None, :]
        return model.energy_breakdown(x).bending_j

    coarse = bent(0.025, 3)  # 0.05 m wide
    fine = bent(0.0125, 5)
    assert fine == pytest.approx(coarse, rel=0.1)


def test_collision_fraction_uniform_and_per_particle_thresholds():
    model = PlyModel(4, 5, 0.02)
    x = model.rest_positions()
    x[..., 2] = np.linspace(0.0, 0.03, 4)[:, None]  # rows at 0, 10, 20, 30 mm
    free = np.ones(model.shape, bool)
    free[0] = False  # the conformed row is not counted
    rep = model.collisions(x, Plane(), 0.015, free=free)
    assert (rep.n_colliding, rep.n_free) == (5, 15)
    assert rep.fraction == pytest.approx(5 / 15)
    assert rep.colliding[1].all() and not rep.colliding[0].any()
    thr = np.full(model.shape, 0.005)
    thr[3] = 0.05
    rep = model.collisions(x, Plane(), thr, free=free)
    assert rep.n_colliding == 5 and rep.colliding[3].all()


def test_bad_grids_are_refused():
    from plans.errors import JobError

    with pytest.raises(JobError):
        PlyModel(1, 5, 0.02)
    with pytest.raises(JobError):
        PlyModel(3, 5, 0.0)
    with pytest.raises(ValueError):
        PlyModel(3, 5, 0.02).energy(np.zeros((5, 3, 3)))


def test_a_folded_hinge_is_a_steep_but_finite_barrier():
    m = Material()
    args = (1.0, 1.0, m.bend_smoothing_rad, m.bend_a1, m.bend_b1, m.bend_a2, m.bend_b2)
    right, folded = bend_energy_of_cos(np.array([0.0, -1.0 + 1e-9]), *args)[0]
    gentle = bend_energy_of_cos(np.array([math.cos(0.5)]), *args)[0][0]
    assert folded > right > 100 * gentle
    e, d1, d2 = bend_energy_of_cos(np.array([-1.0 + 1e-9]), *args)
    assert np.isfinite(e).all() and np.isfinite(d1).all() and np.isfinite(d2).all()
    # A ply crumpled at random keeps finite energy and forces.
    model = PlyModel(4, 4, 0.015)
    x = perturbed(model, 0.02, seed=5)
    assert np.isfinite(model.energy(x)) and np.isfinite(model.gradient(x)).all()
