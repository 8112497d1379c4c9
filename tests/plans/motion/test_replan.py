"""Re-planning a bundle for the registered mold pose: robots stay put in the world, paths follow
the mold, a mold moved out of reach or tilted is refused and nothing is written.

The bundle is the small job of the end-to-end run tests (a 150 mm ply on mold D, 3 stages),
planned once per session.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from plans.errors import InfeasibleError, LayupError
from plans.motion.bundle import load_bundle
from plans.motion.replan import floor_displacement, replan_bundle

JOB = "mold: {builtin: D}\nply: {width_mm: 150, length_mm: 150, link_mm: 15}\nexpert: {stages: 3}\n"


def displacement(dx_m=0.0, dy_m=0.0, yaw_deg=0.0, roll_deg=0.0, dz_m=0.0) -> np.ndarray:
    """``T_nominal_measured``: a turn about z, then about x, and a shift."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Rx
    T[:3, 3] = (dx_m, dy_m, dz_m)
    return T


@pytest.fixture(scope="session")
def small_bundle(tmp_path_factory) -> Path:
    from cell.cli import main

    root = tmp_path_factory.mktemp("replan")
    job = root / "job.yaml"
    job.write_text(JOB)
    assert main(["plan", str(job), "--out", str(root / "plan")]) == 0
    return root / "plan"


@pytest.fixture(scope="session")
def moved(small_bundle, tmp_path_factory):
    """The small bundle re-planned for the mold 5 mm along x, -3 mm along y, turned 1 deg."""
    T = displacement(0.005, -0.003, 1.0)
    out = tmp_path_factory.mktemp("moved") / "plan"
    return T, replan_bundle(small_bundle, T, out), out


def test_floor_displacement_keeps_the_planar_part_and_drops_a_small_tilt():
    T = displacement(0.02, -0.01, 7.0, roll_deg=0.03, dz_m=0.001)
    T_floor, (roll, pitch) = floor_displacement(T)
    assert roll == pytest.approx(0.03, abs=1e-9) and pitch == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(T_floor[:3, 3], T[:3, 3], atol=1e-12)
    assert math.degrees(math.atan2(T_floor[1, 0], T_floor[0, 0])) == pytest.approx(7.0)
    np.testing.assert_allclose(T_floor[2, :3], [0.0, 0.0, 1.0], atol=1e-15)


def test_a_tilted_mold_is_refused_naming_the_tilt_and_nothing_is_written(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(InfeasibleError, match=r"tilted 1\.00 deg \(roll 1\.00 deg"):
        replan_bundle(tmp_path, displacement(0.005, 0.0, 1.0, roll_deg=1.0), out)
    assert not out.exists()


def test_an_out_folder_that_is_not_a_bundle_is_refused_before_any_work(tmp_path):
    out = tmp_path / "notes"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(LayupError, match="not a plan bundle"):
        replan_bundle(tmp_path / "missing", np.eye(4), out)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_a_non_rigid_displacement_is_refused(tmp_path):
    T = np.eye(4)
    T[0, 0] = 1.1
    with pytest.raises(LayupError, match="rigid"):
        replan_bundle(tmp_path, T, tmp_path / "out")


@pytest.mark.slow
def test_the_identity_gives_back_the_planned_trajectories(small_bundle, tmp_path):
    rep = replan_bundle(small_bundle, np.eye(4), tmp_path / "same")
    a, b = load_bundle(small_bundle), load_bundle(tmp_path / "same")
    for name, (t, q, qd) in a.knots.items():
        t2, q2, qd2 = b.knots[name]
        assert t.shape == t2.shape, name
        np.testing.assert_allclose(t2, t, atol=1e-9)
        np.testing.assert_allclose(q2, q, atol=1e-9)
        np.testing.assert_allclose(qd2, qd, atol=1e-9)
        np.testing.assert_allclose(b.T_mold_robot(name), a.T_mold_robot(name), atol=1e-9)
    assert b.manifest["schedule"] == a.manifest["schedule"]
    assert rep.max_joint_change_rad == {"drape": 0.0, "grasp1": 0.0, "grasp2": 0.0}
    assert rep.cycle_time_after_s == pytest.approx(rep.cycle_time_before_s, abs=1e-6)
    reg = b.manifest["registration"]
    np.testing.assert_allclose(reg["T_nominal_measured"], np.eye(4))
    assert reg["source_bundle"] == str(small_bundle.resolve())


@pytest.mark.slow
def test_after_a_small_displacement_the_robots_stand_where_they_stood(small_bundle, moved):
    T_nm, rep, out = moved
    a, b = load_bundle(small_bundle), load_bundle(out)
    # Any nominal pose of the mold in the cell: the robots' world poses must not change.
    T_world_mold = displacement(1.2, -0.4, 30.0)
    T_world_measured = np.array(b.manifest["registration"]["T_nominal_measured"])
    np.testing.assert_allclose(T_world_measured, T_nm, atol=1e-9)
    for name in ("drape", "grasp1", "grasp2"):
        before = T_world_mold @ a.T_mold_robot(name)
        after = T_world_mold @ T_world_measured @ b.T_mold_robot(name)
        np.testing.assert_allclose(after, before, atol=1e-8, err_msg=name)
    assert 0.0 < rep.max_joint_change_rad["drape"]
    assert set(rep.times_s) == {"load", "tasks", "ik", "arms", "motion", "write", "total"}
    for f in ("plan.json", "trajectories.npz", "drape.npz", "grasp.json", "placements.json",
              "joint_paths.npz"):  # fmt: skip
        assert (out / f).is_file(), f
    placed = json.loads((out / "placements.json").read_text())
    np.testing.assert_allclose(placed["T_mold_robot"]["drape"], b.T_mold_robot("drape"))
    with np.load(out / "joint_paths.npz") as z:
        np.testing.assert_allclose(z["drape_T_mold_robot"], b.T_mold_robot("drape"), atol=1e-8)


@pytest.mark.slow
def test_after_a_small_displacement_the_roller_rolls_on_the_mold_where_it_is(small_bundle, moved):
    from plans.drape.result import DrapeResult
    from plans.job import load_job
    from plans.motion.verify import check_rolling
    from plans.placement.tasks import placement_roller
    from plans.robot.model import Iiwa14

    _, _, out = moved
    b = load_bundle(out)
    mold = load_job(b.manifest["job"]["source"]).mold.load()
    paths = DrapeResult.load(out / "drape.npz").paths
    rolls = [(e["stroke"], e["t0_s"], e["t1_s"]) for e in b.manifest["schedule"]
             if e["robot"] == "drape" and e["action"] == "roll"]  # fmt: skip
    assert len(rolls) == len(paths)

    speed = b.manifest["process"]["roller_speed_mps"]

    def rolling(T_mold_robot):
        """Per stroke: (axle's worst distance from one radius off, worst waypoint miss) (m)."""
        out = []
        for w in rolls:
            r = check_rolling(b.knots["drape"], [w], Iiwa14(), placement_roller(), T_mold_robot,
                              mold.surface, paths, speed)  # fmt: skip
            out.append((r.axle_error_m, r.waypoint_miss_m))
        return np.array(out)

    # The new knots at the new base pose: the axle one radius off the surface, through the
    # waypoints of its stroke, in the measured mold frame (but for a stroke or two the planner
    # leaves a few millimetres off, see the next test).
    now = rolling(b.T_mold_robot("drape"))
    assert now[:, 0].max() < 1.5e-3 and now[:, 1].max() < 5e-3
    assert np.median(now[:, 1]) < 2e-4
    # The same knots at the base pose of the plan miss the waypoints: the test sees the move.
    was = rolling(load_bundle(small_bundle).T_mold_robot("drape"))
    assert np.median(was[:, 1]) > 3e-3


@pytest.mark.slow
def test_the_re_planned_bundle_checks_at_every_sample_as_well_as_the_plan(
    small_bundle, moved, capsys
):
    from cell.bench.motion import ACC_TOL, JERK_TOL, SPEED_TOL
    from cell.cli import main

    def check(folder):
        main(["verify", str(folder), "--json"])
        return json.loads(capsys.readouterr().out)

    _, _, out = moved
    now, plan = check(out), check(small_bundle)
    for name, r in now["robots"].items():
        assert r["range_margin_rad"] >= -1e-9 and r["mold_clearance_m"] >= 0.0, name
        assert r["speed_ratio"] <= SPEED_TOL and r["acc_ratio"] <= ACC_TOL, name
        assert r["jerk_ratio"] <= JERK_TOL, name
    assert now["arm_clearance_m"] > 0.0
    # The roller as close to the surface and the waypoints as the plan keeps it (the planner
    # leaves some waypoints of this small job a few millimetres from the roller).
    roll, roll0 = now["rolling"], plan["rolling"]
    assert roll["axle_error_m"] <= max(1e-3, roll0["axle_error_m"] + 5e-4)
    assert roll["max_depth_m"] <= max(1e-3, roll0["max_depth_m"] + 5e-4)
    assert roll["waypoint_miss_m"] <= max(2e-3, roll0["waypoint_miss_m"] + 5e-4)
    assert roll["speed_ratio"] <= SPEED_TOL


@pytest.mark.slow
def test_a_re_planned_bundle_re_plans_for_a_displacement_from_the_nominal_pose(
    small_bundle, moved, tmp_path
):
    T_nm, _, out = moved
    again = load_bundle(replan_bundle(out, T_nm, tmp_path / "again").out)
    b = load_bundle(out)
    for name, (_, q, _) in b.knots.items():
        np.testing.assert_array_equal(again.knots[name][1], q, err_msg=name)
    back = load_bundle(replan_bundle(out, np.eye(4), tmp_path / "back").out)
    a = load_bundle(small_bundle)
    for name in ("drape", "grasp1", "grasp2"):
        np.testing.assert_allclose(back.T_mold_robot(name), a.T_mold_robot(name), atol=1e-8)
    assert back.manifest["registration"]["source_bundle"] == str(out.resolve())


@pytest.mark.slow
def test_a_mold_moved_out_of_reach_is_refused_naming_robot_and_waypoints(small_bundle, tmp_path):
    out = tmp_path / "far"
    with pytest.raises(InfeasibleError) as exc:
        replan_bundle(small_bundle, displacement(0.4, 0.0, 0.0), out)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith("no re-plan for the mold moved by (400.0 mm, 0.0 mm, 0.00 deg)")
    assert "drape: " in msg and "stroke " in msg and " waypoint " in msg
    assert "reach/IK" in msg
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name != "far"]  # no scratch folder left


@pytest.mark.slow
def test_a_failure_while_writing_leaves_an_existing_bundle_as_it_was(
    small_bundle, tmp_path, monkeypatch
):
    import shutil

    import plans.motion.replan as replan

    out = tmp_path / "bundle"
    shutil.copytree(small_bundle, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def broken(folder, man, knots):
        (Path(folder) / "plan.json").write_text("{")
        raise OSError("disk full")

    monkeypatch.setattr(replan, "write_bundle", broken)
    with pytest.raises(LayupError, match="disk full"):
        replan_bundle(small_bundle, displacement(0.002, 0.0, 0.0), out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["bundle"]
