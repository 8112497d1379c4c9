"""Touch registration: where to touch, the rigid fit of the touches, and touching the emulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cell.registration import touch as tm
from cell.registration.errors import RegistrationError
from plans.mold import builtin
from plans.robot.se3 import rot_z
from plans.robot.tools import Roller

R = Roller().radius_m
CONFIG = Path(__file__).resolve().parents[3] / "configs" / "sim.yaml"


def pose(dx_mm=0.0, dy_mm=0.0, dyaw_deg=0.0, dz_mm=0.0):
    T = np.eye(4)
    T[:3, :3] = rot_z(np.radians(dyaw_deg))
    T[:3, 3] = np.array([dx_mm, dy_mm, dz_mm]) * 1e-3
    return T


@pytest.fixture(scope="module")
def mold():
    return builtin("D")


@pytest.fixture(scope="module")
def surface(mold):
    return tm.MoldSurface(*mold.mesh_arrays())


def touches_at(probes, T_world_mold, shift_m=None):
    """The touches a perfect probe makes on the mold at ``T_world_mold``."""
    out = []
    for k, p in enumerate(probes):
        a = T_world_mold[:3, :3] @ p.axle_centre(R) + T_world_mold[:3, 3]
        if shift_m is not None:
            a = a + shift_m[k]
        out.append(tm.Touch(p, a, 1.5, 0.01))
    return out


def error(T_true, T_est):
    E = np.linalg.inv(T_true) @ T_est
    cos = np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)
    return np.linalg.norm(E[:3, 3]), np.degrees(np.arccos(cos))


def test_a_probe_axle_centre_is_one_radius_from_the_solid(mold, surface):
    cands = tm.candidate_probes(mold)
    assert {c.label.split()[0] for c in cands} == {"edge", "top"}
    A = np.array([c.axle_centre(R) for c in cands])
    d = np.linalg.norm(A - surface.closest(A), axis=1)
    # Faces and edges alike: the contact model the fit inverts.
    np.testing.assert_allclose(d, R, atol=2e-4)


def test_chosen_probes_constrain_every_direction_better_than_random_ones(mold):
    cands = tm.candidate_probes(mold)
    chosen = tm.choose_probes(cands, lambda p: True, n=8)
    assert len(chosen) == 8
    labels = [p.label for p in chosen]
    assert any(lab.startswith("edge") for lab in labels)
    eig = np.linalg.eigvalsh(tm.information(chosen, np.zeros(3), 0.15)).min()
    rng = np.random.default_rng(0)
    subsets = [[cands[i] for i in rng.choice(len(cands), 8, replace=False)] for _ in range(50)]
    rand = [np.linalg.eigvalsh(tm.information(sub, np.zeros(3), 0.15)).min() for sub in subsets]
    assert eig > np.percentile(rand, 95)
    # Only the top usable: it still picks 8, but they cannot fix x, y and yaw.
    tops = tm.choose_probes(cands, lambda p: p.label.startswith("top"), n=8)
    assert all(p.label.startswith("top") for p in tops)


def test_more_probes_are_taken_while_a_direction_stays_weak(mold):
    # The arm reaches the top and a single y wall: 8 probes leave y (and yaw) weak, more of
    # what it can reach make up for it, up to the cap; with every probe usable, 8 suffice.
    cands = tm.candidate_probes(mold)

    def usable(p):
        return p.label.startswith("top") or p.label.startswith("edge -y")

    def eig(ps):
        return np.linalg.eigvalsh(tm.information(ps, np.zeros(3), 0.15)).min()

    few = tm.choose_probes(cands, usable, n=8)
    assert len(few) == 8 and eig(few) < tm.PLAN_INFORMATION
    more = tm.choose_probes(cands, usable, n=8, n_max=16, min_information=tm.PLAN_INFORMATION)
    assert 8 < len(more) <= 16 and eig(more) > eig(few)
    assert len(more) == 16 or eig(more) >= tm.PLAN_INFORMATION
    assert more[:8] == few  # the same greedy choice, continued
    enough = tm.choose_probes(cands, lambda p: True, n=8, n_max=16,
                              min_information=tm.PLAN_INFORMATION)  # fmt: skip
    assert len(enough) == 8 and eig(enough) >= tm.PLAN_INFORMATION


def test_the_fit_recovers_a_known_pose_from_a_camera_estimate_mm_off(mold, surface):
    probes = tm.choose_probes(tm.candidate_probes(mold), lambda p: True, n=8)
    T_true = pose(23.0, -17.0, 6.0)
    camera = T_true @ pose(3.0, -2.0, 0.6, 1.0)
    fit = tm.fit_touches(touches_at(probes, T_true), surface, R, camera)
    dp, da = error(T_true, fit.T_world_mold)
    assert dp < 1e-5 and da < 1e-3
    assert fit.inliers.all() and fit.rmse_m < 1e-5


def test_an_outlier_touch_is_dropped_and_the_pose_still_found(mold, surface):
    probes = tm.choose_probes(tm.candidate_probes(mold), lambda p: True, n=9)
    T_true = pose(-12.0, 30.0, -4.0)
    shift = np.zeros((len(probes), 3))
    shift[3] = 0.004 * probes[3].normal_mold  # a touch on dirt (or the table), 4 mm off
    fit = tm.fit_touches(touches_at(probes, T_true, shift), surface, R, T_true @ pose(2, 2, 0.3))
    assert not fit.inliers[3] and fit.inliers.sum() == len(probes) - 1
    assert abs(fit.residuals_m[3]) > 3e-3
    dp, da = error(T_true, fit.T_world_mold)
    assert dp < 1e-5 and da < 1e-3


def test_touches_that_leave_a_direction_free_are_refused():
    cylinder = builtin("cylinder")
    # Touches on a cylinder's skin only: nothing fixes the slide along its axis.
    tops = [p for p in tm.candidate_probes(cylinder) if p.label.startswith("top")]
    tops = tm.choose_probes(tops, lambda p: True, n=8)
    assert len(tops) == 8
    with pytest.raises(RegistrationError, match="unconstrained"):
        tm.fit_touches(
            touches_at(tops, np.eye(4)), tm.MoldSurface(*cylinder.mesh_arrays()), R, pose(1, 1, 0.1)
        )


def test_too_few_touches_meeting_the_mold_are_refused(mold, surface):
    probes = tm.choose_probes(tm.candidate_probes(mold), lambda p: True, n=8)
    touches = touches_at(probes, np.eye(4))
    touches = [tm.Touch(t.probe, None if k % 2 else t.axle_world, 0.0, 0.018)
               for k, t in enumerate(touches)]  # fmt: skip
    with pytest.raises(RegistrationError, match="4 of 8 touches met the mold"):
        tm.fit_touches(touches, surface, R, np.eye(4))


def test_the_approach_is_fast_then_slow_through_the_expected_contact():
    s = np.linspace(0.0, 0.018, 10)
    Q = np.outer(s, np.arange(1, 8))  # a line in joint space, 1..7 rad per m of s
    traj = tm._path_trajectory(Q, s, tm.approach_speed)
    np.testing.assert_allclose(traj.positions_rad[[0, -1]], Q[[0, -1]])
    speed = traj.velocities_rad_s[:, 0]  # joint 1 moves 1 rad per m of s: the speed in s
    travel = traj.positions_rad[:, 0]
    assert speed.max() == pytest.approx(tm.FAST_SPEED_MPS, rel=0.02)
    slow = travel >= tm.STANDOFF_M - tm.SLOW_ZONE_M
    assert speed[slow].max() <= tm.APPROACH_SPEED_MPS * 1.001
    assert np.all(np.diff(travel) >= 0)
    # The acceleration stays within its bound (finite differences of the knots' speeds).
    assert np.abs(np.diff(speed) / np.diff(traj.times_s)).max() <= 0.5 * 1.05


def _route(tour):
    """Every straight move ``touch`` makes between the tour's poses, in order (no touches)."""

    def base(m):
        return tour.q_home if m is None or m.from_home else tour.q_hub

    poses, prev = [tour.q_home], None
    for m in tour.motions:
        if not m.direct:
            if prev is not None:
                poses.append(prev.q_above)
            if m.via_base:
                if prev is not None and prev.q_over is not None:
                    poses.append(prev.q_over)
                poses += [base(prev), base(m)] + ([m.q_over] if m.q_over is not None else [])
            poses.append(m.q_above)
        poses.append(m.q_path[0])
        prev = m
    poses += [prev.q_above] + ([prev.q_over] if prev.q_over is not None else [])
    poses += [base(prev), tour.q_home]
    return list(zip(poses[:-1], poses[1:], strict=True))


@pytest.mark.slow
def test_from_upright_the_tour_reaches_the_near_walls_and_every_move_is_clear():
    # Mold B from the draping robot standing upright: the straight way down to the near
    # (-y) wall's edge runs the roller through the mold; from the hub over the mold, turned
    # high up and lowered, it does not.
    from cell.config import load_config
    from plans.motion.limits import MotionLimits

    mold_b = builtin("B")
    T_wr = load_config(CONFIG).devices["drape_robot"].T_world_device
    T_true = pose(-33.2, 39.6, -2.13)
    planner = tm.ProbePlanner(mold_b, Roller(), np.linalg.inv(T_true) @ T_wr,
                              MotionLimits.iiwa14())  # fmt: skip
    cands = tm.candidate_probes(mold_b, radius_m=R, surface=tm.MoldSurface(*mold_b.mesh_arrays()))
    tour = tm.plan_touches(planner, cands, np.zeros(7), n=8)
    assert tour.q_hub is not tour.q_home
    near = [m for m in tour.motions if m.probe.label.startswith("edge -y")]
    assert near and all(m.q_over is not None for m in near)
    eig = np.linalg.eigvalsh(tm.information([m.probe for m in tour.motions],
                                            np.zeros(3), 0.15)).min()  # fmt: skip
    assert eig >= tm.PLAN_INFORMATION
    for a, b in _route(tour):
        assert planner.line_clear(a, b, margin_m=0.0)


@pytest.mark.slow
def test_touching_the_emulated_mold_finds_where_it_really_stands(mold, surface):
    from cell.config import build_cell, load_config
    from drivers.pybullet.clock import SimClock
    from drivers.pybullet.worlds import world_for_config
    from plans.motion.limits import MotionLimits
    from sim.world import WorldOptions

    config = load_config(CONFIG)
    world = world_for_config(config, WorldOptions(mold="D", ply=False, seed=0))
    devices = build_cell(config, world=world)
    try:
        robot = devices["drape_robot"]
        for d in (robot,):
            d.configure()
            d.activate()
        clock = SimClock(world)
        T_true = pose(18.0, -11.0, 4.0)
        world.set_mold_pose(T_true)
        camera = T_true @ pose(2.0, -1.5, 0.4)  # the camera's estimate, millimetres off
        T_wr = config.devices["drape_robot"].T_world_device
        limits = MotionLimits.iiwa14()
        planner = tm.ProbePlanner(mold, Roller(), np.linalg.inv(camera) @ T_wr, limits)
        q_home = np.array(robot.commanded_position())
        tour = tm.plan_touches(planner, tm.candidate_probes(mold), q_home, n=8)
        assert 8 <= len(tour) <= 16
        touches = tm.touch(robot, clock, tour, planner, T_wr, limits)
        assert all(t.axle_world is not None for t in touches)
        fit = tm.fit_touches(touches, surface, R, camera)
        dp, da = error(T_true, fit.T_world_mold)
        assert dp < 0.2e-3 and da < 0.02
        np.testing.assert_allclose(robot.joint_state().positions_rad, q_home, atol=2e-3)
    finally:
        for d in devices.values():
            d.close()
        world.close()


def test_the_fit_places_a_mesh_mold_touched_as_the_real_object(tmp_path):
    import trimesh

    from plans.mold import Mold, heightfield_solid_mesh, load_mesh_mold
    from plans.surface import AnalyticHeightField, Rect, Surface

    def fn(x, y):  # a plate with a flange, an off-centre boss and a ridge
        boss = 0.03 * np.exp(-(((x - 0.04) / 0.05) ** 2 + ((y + 0.02) / 0.04) ** 2))
        ridge = 0.02 * np.exp(-(((y - 0.05) / 0.03) ** 2)) * (np.abs(x) < 0.12)
        return 0.015 + boss + ridge, np.zeros_like(x), np.zeros_like(y)

    solid = AnalyticHeightField(fn)
    fp = Rect(-0.16, 0.16, -0.12, 0.12)
    shape = Mold("plate", "test", solid, Surface(solid, fp), fp, 0.05, 0.0)
    verts, faces = heightfield_solid_mesh(shape, 0.002)
    path = tmp_path / "plate.stl"
    trimesh.Trimesh(verts * 1e3, faces, process=False).export(path)
    mold = load_mesh_mold(path, units="mm")
    truth = tm.MoldSurface(verts, faces)  # the object as it is; the fit knows the loaded mold
    model = tm.MoldSurface(*mold.mesh_arrays())
    probes = tm.choose_probes(tm.candidate_probes(mold, radius_m=R, surface=model),
                              lambda p: True, n=8, scale_m=0.16)  # fmt: skip
    T_true = pose(-21.0, 14.0, 3.5)
    touches = []
    for p in probes:  # slide the roller along the probe's normal until it meets the object
        s = 0.0
        for _ in range(8):
            a = p.axle_centre(R, s)
            s -= np.linalg.norm(a - truth.closest(a[None])[0]) - R
        a = T_true[:3, :3] @ p.axle_centre(R, s) + T_true[:3, 3]
        touches.append(tm.Touch(p, a, 1.5, 0.01))
    fit = tm.fit_touches(touches, model, R, T_true @ pose(2.5, -1.5, 0.4), scale_m=0.16)
    dp, da = error(T_true, fit.T_world_mold)
    assert dp < 5e-5 and da < 0.01
