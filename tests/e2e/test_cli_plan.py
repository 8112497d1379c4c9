"""``layup plan`` and ``layup verify``: the bundle of mold D, its schedule, its refusals."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from cell.cli import main
from plans.motion.bundle import BundleError, load_bundle


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    "process, message",
    [("roller_speed_mm_s: 60", "roller_speed_mm_s = 60 mm/s is out of range"),
     ("drape_force_n: 40", "drape_force_n = 40 N is out of range")],
)  # fmt: skip
def test_process_outside_the_bounds_is_refused_when_planned(capsys, tmp_path, process, message):
    job = tmp_path / "job.yaml"
    job.write_text("mold: {builtin: D}\nply: {width_mm: 375, length_mm: 375, link_mm: 18.75}\n"
                   f"process: {{{process}}}\n")  # fmt: skip
    code, out, err = run(capsys, "plan", str(job), "--out", str(tmp_path / "o"))
    assert code == 2 and message in err, err
    assert len(err.strip().splitlines()) == 1 and not out
    assert not (tmp_path / "o").exists()


def test_plan_needs_a_job(capsys, tmp_path):
    code, _, err = run(capsys, "plan", "--out", str(tmp_path / "o"))
    assert code == 2 and "give a job file or --mold NAME" in err


def test_verify_refuses_a_folder_without_a_bundle(capsys, tmp_path):
    code, _, err = run(capsys, "verify", str(tmp_path))
    assert code == 2 and "has no plan.json" in err and len(err.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def bundle_d(tmp_path_factory):
    """Mold D planned from a job file, as ``layup plan`` writes it."""
    from cell.commands.plan import plan_cell, write_plan
    from plans.job import load_job

    root = tmp_path_factory.mktemp("plan-d")
    job_file = root / "d.yaml"
    job_file.write_text("mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, "
                        "link_mm: 15}\nexpert: {stages: 12}\n")  # fmt: skip
    job = load_job(job_file)
    pc = plan_cell(job)
    out = root / "bundle"
    out.mkdir()
    man = write_plan(out, pc)
    return job_file, out, man, pc


@pytest.mark.slow
def test_bundle_files_and_knots(bundle_d):
    _, out, man, pc = bundle_d
    for f in (
        "plan.json",
        "trajectories.npz",
        "timeline.png",
        "motion.png",
        "placements.json",
        "joint_paths.npz",
        "grasp.json",
        "drape.npz",
        "layout.png",
    ):
        assert (out / f).is_file(), f
    b = load_bundle(out)
    assert b.manifest["schema"] == 1
    for name in ("drape", "grasp1", "grasp2"):
        t, q, qd = b.knots[name]
        assert t[0] == 0.0 and abs(t[-1] - man["cycle_time_s"]) < 1e-6
        assert np.allclose(qd[0], 0.0) and np.allclose(qd[-1], 0.0)
        T = np.array(man["robots"][name]["T_mold_robot"])
        assert np.allclose(T, pc.cell.robot(name).evaluation.placement.T_mold_robot)
    assert man["roller"]["radius_m"] == pytest.approx(0.025)
    assert len(man["limits"]["max_jerk_rad_s3"]) == 7


@pytest.mark.slow
def test_schedule_order(bundle_d):
    """Per stage the grasping robots act first; the draping robot rolls while they hold."""
    _, _, man, _ = bundle_d
    sched = man["schedule"]
    stages = sorted({e["stage"] for e in sched})
    for s in stages:
        rolls = [e for e in sched if e["stage"] == s and e["action"] == "roll"]
        acts = [e for e in sched if e["stage"] == s and e["robot"] != "drape"
                and e["action"] in ("grasp", "regrasp", "reposition", "release")]  # fmt: skip
        if rolls and acts:
            assert max(e["t1_s"] for e in acts) <= min(e["t0_s"] for e in rolls) + 1e-9
        for r in rolls:  # while rolling, the grasping robots stand still
            during = [
                e
                for e in sched
                if e["robot"] != "drape"
                and e["t0_s"] < r["t1_s"] - 1e-9
                and e["t1_s"] > r["t0_s"] + 1e-9
            ]
            assert {e["action"] for e in during} <= {"hold", "wait"}, (s, during)
        for a in acts:  # while they act, the draping robot waits
            during = [
                e
                for e in sched
                if e["robot"] == "drape"
                and e["t0_s"] < a["t1_s"] - 1e-9
                and e["t1_s"] > a["t0_s"] + 1e-9
            ]
            assert {e["action"] for e in during} <= {"wait"}, (s, during)
    # Every robot's entries tile its timeline from 0 to the cycle time.
    for name in ("drape", "grasp1", "grasp2"):
        mine = sorted((e for e in sched if e["robot"] == name), key=lambda e: e["t0_s"])
        assert mine[0]["t0_s"] == 0.0 and mine[-1]["t1_s"] == pytest.approx(man["cycle_time_s"])
        assert all(abs(a["t1_s"] - b["t0_s"]) < 1e-5 for a, b in zip(mine, mine[1:], strict=False))
    assert sum(e["action"] == "roll" for e in sched) == len(bundle_d[3].result.paths)


@pytest.mark.slow
def test_verify_holds_every_target(capsys, bundle_d):
    _, out, _, _ = bundle_d
    code, outp, err = run(capsys, "verify", str(out), "--json")
    rep = json.loads(outp)
    assert code == 0, (err, rep["failures"])
    for r in rep["robots"].values():
        assert r["speed_ratio"] <= 1.01 and r["acc_ratio"] <= 1.05 and r["jerk_ratio"] <= 1.0
        assert r["range_margin_rad"] >= -1e-9 and r["mold_clearance_m"] >= 0.0
    roll = rep["rolling"]
    assert roll["axle_error_m"] <= 1e-3 and roll["max_depth_m"] <= 1e-3
    assert roll["speed_ratio"] <= 1.01 and roll["waypoint_miss_m"] <= 2e-3
    assert rep["arm_clearance_m"] > 0.0


def _copy(out, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(out, dst)
    return dst


@pytest.mark.slow
def test_unknown_schema_is_refused(capsys, bundle_d, tmp_path):
    dst = _copy(bundle_d[1], tmp_path)
    man = json.loads((dst / "plan.json").read_text())
    man["schema"] = 99
    (dst / "plan.json").write_text(json.dumps(man))
    code, _, err = run(capsys, "verify", str(dst))
    assert code == 2 and "unknown schema 99" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_missing_trajectories_are_refused(capsys, bundle_d, tmp_path):
    dst = _copy(bundle_d[1], tmp_path)
    (dst / "trajectories.npz").unlink()
    code, _, err = run(capsys, "verify", str(dst))
    assert code == 2 and "has no trajectories.npz" in err


@pytest.mark.slow
def test_changed_job_file_is_refused(bundle_d):
    job_file, out, _, _ = bundle_d
    text = job_file.read_text()
    try:
        job_file.write_text(text.replace("stages: 12", "stages: 10"))
        with pytest.raises(BundleError, match="changed since the bundle was planned"):
            load_bundle(out)
    finally:
        job_file.write_text(text)
    load_bundle(out)  # as it was: accepted again


@pytest.mark.slow
def test_changed_mold_is_refused(bundle_d, tmp_path):
    from plans.motion import bundle as B

    _, out, man, pc = bundle_d
    dst = _copy(out, tmp_path)
    other = dataclasses.replace(pc.job.mold, builtin="C")
    m = json.loads((dst / "plan.json").read_text())
    m["mold"]["sha256"] = B.mold_fingerprint(dataclasses.replace(pc.job, mold=other),
                                             other.load())["sha256"]  # fmt: skip
    (dst / "plan.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="mold 'builtin:D' changed"):
        load_bundle(dst)


def _to_polyline(p, line):
    """Distance (m) from point ``p`` (3,) to the polyline ``line`` (n, 3)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-18), 0.0, 1.0)
    return float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())


@pytest.mark.slow
def test_sliding_regrasps_follow_the_edge_and_close_at_the_new_point(bundle_d):
    from plans.robot.model import Iiwa14

    _, out, man, _ = bundle_d
    b = load_bundle(out)
    grasp = json.loads((out / "grasp.json").read_text())
    robot = Iiwa14()
    T_tcp = np.asarray(man["gripper"]["T_flange_tcp"], float)
    slid = [r for r in man["regrasps"] if r["how"] == "slide"]
    assert slid, man["regrasps"]
    assert all(r["why"] for r in man["regrasps"] if r["how"] != "slide")
    for r in slid:
        name, stage = r["robot"], r["stage"]
        row = next(s for s in grasp["robots_plan"][int(name[-1]) - 1]["stages"]
                   if s["stage"] == stage)  # fmt: skip
        way = np.asarray(row["slide_m"], float)
        ev = [e for e in man["gripper_events"] if e["robot"] == name and e["stage"] == stage]
        assert [e["command"] for e in ev] == ["open", "air_jet", "close"]
        t0 = ev[1]["t_s"] + ev[1]["duration_s"]
        t1 = ev[2]["t_s"]
        t, q, _ = b.knots[name]
        T_mr = np.asarray(man["robots"][name]["T_mold_robot"], float)
        ts = np.linspace(t0, t1, 40)
        Q = np.column_stack([np.interp(ts, t, q[:, j]) for j in range(7)])
        tcp = np.array([(T_mr @ robot.fk(qi) @ T_tcp)[:3, 3] for qi in Q])
        # The open fingers stay on the edge's way (well inside their 20 mm half gap) and
        # close where the new point is, not where it is to be held.
        assert max(_to_polyline(p, way) for p in tcp) < 0.005
        assert np.linalg.norm(tcp[-1] - way[-1]) < 0.002
        assert np.linalg.norm(tcp[0] - way[0]) < 0.002
