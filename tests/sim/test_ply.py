"""The emulated ply's rules: roller tack with its threshold, mismatch scaling, grasp fallback."""

from __future__ import annotations

import numpy as np
import pytest

from plans.material import Material
from sim.ply import EmulatedPly, MaterialMismatch, RollerState
from sim.world import _job_drape


@pytest.fixture(scope="module")
def drape():
    return _job_drape("builtin:D")


def make_ply(drape, **kw):
    job, _, d = drape
    seed = np.zeros(d.drape.shape, bool)
    seed[7:10, 7:10] = True
    return EmulatedPly(d.drape.nodes, job.ply.link_m, job.material, initially_tacked=seed, **kw)


def roller_over(ply, rc, force_n):
    p = ply.draped[rc]
    T = np.eye(4)
    T[:3, 3] = p + [0.0, 0.0, 0.025]  # axle 25 mm above the node, axle along world y
    return RollerState(T, 0.025, 0.04, force_n)


def test_roller_tacks_only_what_it_presses_hard_enough(drape):
    ply = make_ply(drape)
    before = ply.tacked.copy()
    assert ply.tack_under(roller_over(ply, (2, 8), 3.0), np.eye(4)) == 0
    n = ply.tack_under(roller_over(ply, (2, 8), 20.0), np.eye(4))
    assert n > 0 and ply.tacked[2, 8]
    new = ply.tacked & ~before
    rows, cols = np.nonzero(new)
    # Within the roller's width across the axle, and near the contact line along the stroke.
    assert np.all(np.abs(ply.draped[rows, cols, 1] - ply.draped[2, 8, 1]) <= 0.02 + 1e-9)
    assert np.all(np.abs(ply.draped[rows, cols, 0] - ply.draped[2, 8, 0]) <= 0.016)


def test_less_tacky_ply_needs_more_force(drape):
    ply = make_ply(drape, mismatch=MaterialMismatch(tack_scale=0.25))
    assert ply.tack_under(roller_over(ply, (2, 8), 15.0), np.eye(4)) == 0
    assert ply.tack_under(roller_over(ply, (2, 8), 25.0), np.eye(4)) > 0


def test_mismatch_scales_the_material():
    m = MaterialMismatch(stiffness_scale=2.0, bending_scale=0.5).apply(Material())
    base = Material()
    assert m.spring_k_n_m == 2 * base.spring_k_n_m
    assert m.bend_energy_scale_j == 0.5 * base.bend_energy_scale_j
    with pytest.raises(ValueError):
        MaterialMismatch(tack_scale=0.0)


def test_fingers_take_nearest_nodes_without_a_grasp_point(drape):
    ply = make_ply(drape)  # no planned grasp points
    T = np.eye(4)
    T[:3, 3] = ply.positions[16, 16] + [0.0, 0.0, 0.01]
    assert ply.grasp("g", T, np.eye(4)) == 2
    held = {tuple(rc) for rc in ply.held_nodes("g")}
    assert (16, 16) in held
    T[:3, 3] = [1.0, 1.0, 1.0]
    assert ply.grasp("h", T, np.eye(4)) == 0


def _script(ply):
    """Tack under a roller, take a corner, lift it in steps, let go: the positions each time."""
    out = []
    ply.tack_under(roller_over(ply, (2, 8), 20.0), np.eye(4))
    ply.update(np.eye(4), {})
    out.append(ply.positions.copy())
    T = np.eye(4)
    T[:3, 3] = ply.positions[16, 16] + [0.0, 0.0, 0.01]
    assert ply.grasp("g", T, np.eye(4)) == 2
    for dz in (0.01, 0.02, 0.03):
        lifted = T.copy()
        lifted[2, 3] += dz
        ply.update(np.eye(4), {"g": lifted})
    out.append(ply.positions.copy())
    ply.open_fingers("g")
    ply.air_jet("g")
    ply.update(np.eye(4), {})
    out.append(ply.positions.copy())
    return out


def test_ply_worker_settles_exactly_as_in_process(drape):
    local = make_ply(drape)
    worker = make_ply(drape, worker=True)
    try:
        for a, b in zip(_script(local), _script(worker), strict=True):
            np.testing.assert_array_equal(a, b)
        # The lift moved the held corner: the comparison is not between two unmoved plies.
        first, lifted, _ = _script(make_ply(drape))
        assert np.abs(lifted - first).max() > 0.01
        wall_s, solves, cpu_s = worker.worker_time()
        assert solves == 6 and wall_s > 0 and cpu_s > 0
        assert local.worker_time() is None
    finally:
        worker.close()
        worker.close()  # idempotent


def test_a_lost_ply_worker_is_reported_not_waited_for(drape):
    from sim.ply_worker import PlyWorkerError

    ply = make_ply(drape, worker=True)
    try:
        assert ply.positions.shape == ply.draped.shape  # the first solve is in
        ply._settle._proc.kill()
        ply._settle._proc.wait()
        with pytest.raises(PlyWorkerError, match="ply worker exited"):
            ply.update(np.eye(4), {})
            _ = ply.positions
    finally:
        ply.close()


def _jaw_on_edge(ply, a, b, lift_m):
    """TCP frame on the x_max edge between nodes ``a`` and ``b``: x along the edge, z into the
    ply, lifted by ``lift_m``."""
    p = ply.positions
    x = p[b] - p[a]
    x /= np.linalg.norm(x)
    z = p[a[0], a[1] - 1] - p[a]
    z -= (z @ x) * x
    z /= np.linalg.norm(z)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = 0.5 * (p[a] + p[b]) + [0.0, 0.0, lift_m]
    return T


def _held_edge(drape):
    """Grasp (3, 16)-(4, 16) and lift it 40 mm; return the ply and the TCP pose."""
    pairs = np.array([[[r, 16], [r + 1, 16]] for r in range(16)])
    ply = make_ply(drape, grasp_pairs=pairs)
    T = _jaw_on_edge(ply, (3, 16), (4, 16), 0.0)
    assert ply.grasp("g", T, np.eye(4)) == 2
    for dz in np.linspace(0.005, 0.04, 8):
        lifted = T.copy()
        lifted[2, 3] += dz
        ply.update(np.eye(4), {"g": lifted})
    return ply, lifted


def test_an_edge_slides_through_open_fingers_to_the_next_grasp_point(drape):
    ply, T = _held_edge(drape)
    ply.open_fingers("g")
    assert ply.air_jet("g") == 2
    link = drape[0].ply.link_m
    # Slide three links along the jaw (the TCP's x), 2 mm a step.
    for step in np.arange(0.002, 3 * link + 1e-9, 0.002):
        moved = T.copy()
        moved[:3, 3] += step * T[:3, 0]
        ply.update(np.eye(4), {"g": moved})
        # The edge stays in the gap: some edge point lies within the fingers' reach.
        d = np.linalg.norm(ply.positions[:, 16] - moved[:3, 3], axis=1)
        assert d.min() < ply.reach_m
    assert ply.gaps["g"].s == pytest.approx(6.5, abs=0.6)
    # The edge did not fall: the point now between the fingers lies in their gap, where a
    # ply let go of hangs 40 mm from them (measured).
    jaw = ply.positions[6:8, 16].mean(axis=0)
    assert np.linalg.norm(jaw - moved[:3, 3]) < ply.gap_half_m
    fallen, _ = _held_edge(drape)
    fallen.release("g")
    fallen.update(np.eye(4), {})
    assert np.linalg.norm(fallen.positions[6:8, 16].mean(axis=0) - moved[:3, 3]) > 0.03
    assert ply.grasp("g", moved, np.eye(4)) == 2
    assert {tuple(n) for n in ply.held_nodes("g")} in ({(6, 16), (7, 16)}, {(5, 16), (6, 16)},
                                                          {(7, 16), (8, 16)})  # fmt: skip
    assert "g" not in ply.gaps


def test_backing_out_of_open_fingers_lets_the_edge_fall(drape):
    ply, T = _held_edge(drape)
    ply.open_fingers("g")
    ply.air_jet("g")
    before = ply.positions[3:5, 16, 2].mean()
    for back in np.linspace(0.005, 0.06, 12):
        out = T.copy()
        out[:3, 3] -= back * T[:3, 2]
        ply.update(np.eye(4), {"g": out})
        if back < 0.02:
            # Backing away does not drag the edge: it lies where it was.
            assert ply.positions[3:5, 16, 2].mean() == pytest.approx(before, abs=1e-3)
    assert "g" not in ply.gaps
    assert ply.positions[3:5, 16, 2].mean() < before - 0.01


def test_open_fingers_pushed_across_the_edge_carry_it(drape):
    ply, T = _held_edge(drape)
    ply.open_fingers("g")
    ply.air_jet("g")
    before = ply.positions[3:5, 16, 2].mean()
    up = T.copy()
    # The jaw's y axis is across the ply: 30 mm along it, 10 mm past half the opening.
    up[:3, 3] += 0.03 * T[:3, 1]
    ply.update(np.eye(4), {"g": up})
    # The finger on that side pushed the edge along: it lies at the gap's edge, 10 mm on.
    c = ply.positions[3:5, 16].mean(axis=0)
    assert (c - T[:3, 3]) @ T[:3, 1] == pytest.approx(0.03 - ply.gap_half_m, abs=2e-3)
    assert abs(ply.positions[3:5, 16, 2].mean() - before) > 5e-3


def test_a_jaw_sliding_off_the_edge_s_end_lets_it_go(drape):
    ply, T = _held_edge(drape)
    ply.open_fingers("g")
    ply.air_jet("g")
    link = drape[0].ply.link_m
    # Towards row 0: the end node stays between the fingers while the jaw covers it ...
    for step in np.arange(0.002, 3.5 * link + 1e-9, 0.002):
        moved = T.copy()
        moved[:3, 3] -= step * T[:3, 0]
        ply.update(np.eye(4), {"g": moved})
    assert "g" in ply.gaps and ply.gaps["g"].s == pytest.approx(0.0, abs=0.3)
    # ... and once the jaw is past it by more than half its width, the edge is out.
    for step in np.arange(0.002, 0.03, 0.002):
        past = moved.copy()
        past[:3, 3] -= step * T[:3, 0]
        ply.update(np.eye(4), {"g": past})
    assert "g" not in ply.gaps
