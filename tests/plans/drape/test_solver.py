"""The partial-drape Newton solver on cases with a known answer."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import brentq

from plans.drape.particles import PlyModel
from plans.drape.solver import ContactPenalty, DrapeSolver, SolveOptions
from plans.errors import JobError
from plans.material import Material


class Plane:
    def __init__(self, z0: float = 0.0) -> None:
        self.z0 = z0

    def distance(self, p_mold: np.ndarray) -> np.ndarray:
        return p_mold[:, 2] - self.z0


def hanging_ribbon(span_m: float, material: Material, cols: int = 41, link_m: float = 0.01):
    model = PlyModel(2, cols, link_m, material)
    fixed = np.zeros(model.shape, bool)
    fixed[:, [0, -1]] = True
    targets = model.rest_positions()
    targets[:, -1, 0] = span_m
    return model, fixed, targets


def held_ply(rows=10, cols=12, link_m=0.02, height_m=0.12, material=None):
    """A ply conformed along its first two rows on a table, held at two nodes of its far edge."""
    model = PlyModel(rows, cols, link_m, material)
    fixed = np.zeros(model.shape, bool)
    fixed[:2] = True
    c = cols // 2 - 1
    fixed[-1, c : c + 2] = True
    targets = model.rest_positions()
    targets[-1, c : c + 2, 1] = 0.6 * (rows - 1) * link_m
    targets[-1, c : c + 2, 2] = height_m
    return model, fixed, targets, (c, c + 2)


def test_ribbon_without_bending_hangs_as_a_catenary():
    # Stiff in tension, no bending: the centre line is a catenary of the ribbon's length
    # between the two supports (the default shear only keeps the two rows from sliding).
    material = Material(bend_energy_scale_j=0.0)
    span, length = 0.3, 0.4
    model, fixed, targets = hanging_ribbon(span, material)
    res = DrapeSolver(model).solve(fixed, targets)
    assert res.converged, res.message
    a = brentq(lambda a: 2 * a * math.sinh(span / (2 * a)) - length, 1e-3, 10.0)
    sag = a * (math.cosh(span / (2 * a)) - 1)
    z = res.positions[..., 2]
    assert -z.min() == pytest.approx(sag, rel=0.01)
    # The whole curve, not just its lowest point: z(x) of the catenary at the particles' x.
    x = res.positions[0, :, 0]
    z_cat = a * np.cosh((x - span / 2) / a) - a * math.cosh(span / (2 * a))
    assert np.abs(z[0] - z_cat).max() < 0.01 * sag
    # Symmetric about mid-span.
    assert np.allclose(z, z[:, ::-1], atol=1e-6)
    assert np.allclose(res.positions[:, :, 0] + res.positions[:, ::-1, 0], span, atol=1e-6)


def test_all_fixed_is_converged_without_steps():
    model = PlyModel(4, 4, 0.02)
    x = model.rest_positions()
    res = DrapeSolver(model).solve(np.ones(model.shape, bool), x)
    assert res.converged and res.iterations == 0 and res.n_free == 0
    assert np.array_equal(res.positions, x)


def test_cold_start_is_sagged_not_the_straight_saddle():
    model, fixed, targets = hanging_ribbon(0.3, Material(), cols=21, link_m=0.02)
    solver = DrapeSolver(model)
    guess = solver.initial_guess(fixed, targets)
    assert guess[..., 2].min() < -0.02
    assert np.array_equal(guess[fixed], targets[fixed])


def test_solution_is_a_minimum_with_zero_free_force():
    model, fixed, targets, _ = held_ply()
    solver = DrapeSolver(model)
    res = solver.solve(fixed, targets)
    assert res.converged, res.message
    g = model.gradient(res.positions)
    assert np.abs(g[~fixed]).max() <= 1e-4 * model.particle_weight_n
    assert res.grad_norm_n == pytest.approx(np.abs(g[~fixed]).max(), rel=1e-6, abs=1e-15)
    # Any small move of the free particles raises the energy.
    rng = np.random.default_rng(0)
    for _ in range(5):
        dx = np.zeros_like(res.positions)
        dx[~fixed] = rng.normal(scale=1e-4, size=((~fixed).sum(), 3))
        assert model.energy(res.positions + dx) > res.energy_j
    b = res.breakdown
    assert b.total_j == pytest.approx(b.spring_j + b.shear_j + b.bending_j + b.gravity_j)
    assert res.energy_j == pytest.approx(model.energy(res.positions))


def test_warm_start_converges_in_a_few_steps_to_the_cold_answer():
    model, fixed, targets, (c0, c1) = held_ply()
    solver = DrapeSolver(model)
    first = solver.solve(fixed, targets)
    moved = targets.copy()
    moved[-1, c0:c1, 2] += 0.01
    moved[-1, c0:c1, 1] -= 0.005
    warm = solver.solve(fixed, moved, warm=first)
    cold = DrapeSolver(model).solve(fixed, moved)
    assert warm.converged and cold.converged
    assert warm.start == "warm" and cold.start == "cold"
    assert warm.iterations <= 8
    assert warm.iterations < cold.iterations
    assert warm.energy_j == pytest.approx(cold.energy_j, rel=1e-6)
    assert np.abs(warm.positions - cold.positions).max() < 1e-4
    # A warm start from a state that is not the last solution (no cached factor) also works.
    other = solver.solve(fixed, targets, warm=cold.positions)
    assert other.converged and other.energy_j == pytest.approx(first.energy_j, rel=1e-6)


def test_a_state_without_its_factor_warm_starts_by_its_first_order_response():
    # A result sent to another process loses its factorised Hessian (the predictor); the
    # solver then factorises the Hessian at the state and predicts as with its own.
    model, fixed, targets, (c0, c1) = held_ply()
    solver = DrapeSolver(model)
    first = solver.solve(fixed, targets)
    assert first.predictor is not None
    bare = replace(first, predictor=None)
    moved = targets.copy()
    moved[-1, c0:c1, 2] += 0.01
    own = solver.solve(fixed, moved, warm=first)
    again = solver.solve(fixed, moved, warm=bare)
    spread = solver.solve(fixed, moved, warm=first.positions)  # positions only: no response
    assert own.converged and again.converged and spread.converged
    assert again.energy_j == pytest.approx(own.energy_j, rel=1e-9)
    assert again.iterations <= own.iterations + 1
    assert again.iterations < spread.iterations


def test_a_solve_cut_short_says_it_did_not_converge():
    model, fixed, targets, _ = held_ply()
    res = DrapeSolver(model).solve(fixed, targets, max_iter=1)
    assert not res.converged
    assert res.iterations == 1
    assert "not converged" in res.message
    assert res.grad_norm_n > 1e-4 * model.particle_weight_n
    assert np.isfinite(res.energy_j)


def test_lifting_the_grasp_point_raises_energy_and_lowers_collisions():
    energies, fractions = [], []
    for h in (0.04, 0.08, 0.12, 0.16):
        model, fixed, targets, _ = held_ply(height_m=h)
        res = DrapeSolver(model).solve(fixed, targets)
        assert res.converged, res.message
        energies.append(res.energy_j)
        fractions.append(model.collisions(res.positions, Plane(), 0.01, free=~fixed).fraction)
    assert np.all(np.diff(energies) > 0)
    assert np.all(np.diff(fractions) <= 0) and fractions[0] > fractions[-1]


def test_contact_penalty_keeps_the_free_ply_off_the_mold():
    # A ribbon between two supports 30 mm above a table sags through it without contact.
    model, fixed, targets = hanging_ribbon(0.38, Material(), cols=21, link_m=0.02)
    targets[..., 2] = 0.03
    plain = DrapeSolver(model).solve(fixed, targets)
    assert plain.positions[..., 2].min() < -0.02
    options = SolveOptions(contact=ContactPenalty(Plane(), clearance_m=0.002, stiffness_n_m=500.0))
    res = DrapeSolver(model, options).solve(fixed, targets)
    assert res.converged, res.message
    # Held at the clearance, less the penalty's give: weight / stiffness is well below 1 mm.
    assert res.positions[..., 2].min() > 0.001
    assert res.breakdown.contact_j > 0.0
    assert res.energy_j == pytest.approx(res.breakdown.total_j)


def test_the_warm_start_predictor_leaves_the_contact_penalty_out_of_the_coupling():
    # A ribbon resting on a table, one support raised 1 mm. With the penalty's force taken
    # into the coupling, the predicted start was 18 N out of balance, worse than spreading the
    # move (0.06 N), and took 23 Newton steps; the response proper starts at 0.02 N.
    model, fixed, targets = hanging_ribbon(0.38, Material(), cols=21, link_m=0.02)
    targets[..., 2] = 0.03
    options = SolveOptions(contact=ContactPenalty(Plane(), clearance_m=0.002, stiffness_n_m=500.0))
    solver = DrapeSolver(model, options)
    rest = solver.solve(fixed, targets)
    assert rest.converged and rest.predictor is not None and rest.breakdown.contact_j > 0.0
    raised = targets.copy()
    raised[:, -1, 2] += 0.001
    ff, tf = solver._check(fixed, raised)
    plan = solver._plan(ff)

    def force(start):
        return float(np.abs(solver._evaluate1(plan, start)[1]).max())

    predicted = force(solver._warm(plan, tf, rest.positions, rest.predictor))
    spread = force(solver._warm(plan, tf, rest.positions))
    assert predicted < 0.5 * spread
    warm = solver.solve(fixed, raised, warm=rest)
    other = solver.solve(fixed, raised, warm=rest.positions)
    assert warm.converged and other.converged
    assert warm.iterations < other.iterations
    assert warm.energy_j == pytest.approx(other.energy_j, rel=1e-6)


def test_bad_input_is_refused_with_a_clear_error():
    model = PlyModel(4, 4, 0.02)
    solver = DrapeSolver(model)
    x = model.rest_positions()
    with pytest.raises(JobError, match="no particle is fixed"):
        solver.solve(np.zeros(model.shape, bool), x)
    with pytest.raises(JobError, match="shape"):
        solver.solve(np.ones((3, 4), bool), x)
    bad = x.copy()
    bad[0, 0, 0] = np.nan
    fixed = np.zeros(model.shape, bool)
    fixed[0] = True
    with pytest.raises(JobError, match="finite"):
        solver.solve(fixed, bad)
    with pytest.raises(JobError):
        SolveOptions(max_iter=-1)


def test_a_ply_held_only_by_grippers_hangs_down_like_a_curtain():
    # Only two grasp pairs on one edge are fixed (the fully unconformed stage): the cold start
    # hangs the ply below the held line, so it takes few steps, and the ply hangs its length.
    rows = 12
    model = PlyModel(rows, 12, 0.025)
    fixed = np.zeros(model.shape, bool)
    fixed[-1, 2:4] = fixed[-1, -4:-2] = True
    targets = model.rest_positions()
    targets[..., 2] = 0.4
    res = DrapeSolver(model).solve(fixed, targets)
    assert res.converged and res.iterations <= 15
    drop = 0.4 - res.positions[..., 2].min()
    assert drop == pytest.approx((rows - 1) * 0.025, rel=0.03)
    assert (res.positions[0, :, 2] < res.positions[-1, :, 2]).all()


def test_solver_assembly_and_banded_factor_match_the_model_hessian():
    # The solver assembles the free-free Hessian through its own CSR and band layout; it must be
    # the model's Hessian restricted to the free DOFs, and its factor must solve with it.
    model, fixed, targets, _ = held_ply(rows=7, cols=8)
    solver = DrapeSolver(model)
    x = solver.initial_guess(fixed, targets)
    plan = solver._plan(fixed.reshape(-1))
    _, g, data, _ = solver._evaluate2(plan, x.reshape(-1, 3), full=True)
    h_free = solver._csr(plan, data).toarray()
    h_model = model.hessian(x).toarray()[np.ix_(plan.free_dofs, plan.free_dofs)]
    assert np.allclose(h_free, h_model, rtol=1e-12, atol=1e-9 * np.abs(h_model).max())
    assert np.allclose(g, model.gradient(x).reshape(-1)[plan.free_dofs], atol=1e-12)
    shift = 1e-3 * np.abs(np.diag(h_model)).max() + abs(np.linalg.eigvalsh(h_model).min())
    fac = plan.factor(data, shift)
    assert fac is not None
    b = np.random.default_rng(0).normal(size=g.size)
    assert np.allclose((h_model + shift * np.eye(g.size)) @ fac.solve(b), b, atol=1e-8)


def test_a_ply_stood_up_on_a_held_edge_falls_over_instead_of_stalling_at_the_saddle():
    # Held along one edge and stood straight up, the ply is an inverted pendulum: its weight
    # compresses the links, and the upright state is a stationary point with negative
    # curvature (a saddle). Newton with the compressed springs clamped is blind to that
    # curvature and, by symmetry, would settle on it; the solver must leave it and hang down.
    model = PlyModel(6, 4, 0.02)
    fixed = np.zeros(model.shape, bool)
    fixed[0] = True
    rest = model.rest_positions()
    upright = np.stack([rest[..., 0], np.zeros(model.shape), rest[..., 1]], axis=-1)
    res = DrapeSolver(model).solve(fixed, upright, warm=upright)
    assert res.converged, res.message
    top = res.positions[-1, :, 2]
    assert (top < -0.5 * (model.rows - 1) * model.link_m).all()
    assert res.energy_j < model.energy(upright)
