"""``layup register`` and the setup phase of ``layup run``: a misplaced mold found and planned for.

On the emulated cell of ``configs/sim.yaml`` with the small plan of mold D
(``conftest.small_plan``): the camera and the touches find an injected offset, the bundle is
re-planned for it, and a run on a misplaced mold registers first and completes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cell.cli import main
from plans.motion.bundle import load_bundle

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim.yaml"


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def offset_pose(dx_mm, dy_mm, dyaw_deg):
    c, s = math.cos(math.radians(dyaw_deg)), math.sin(math.radians(dyaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = dx_mm * 1e-3, dy_mm * 1e-3
    return T


@pytest.mark.slow
def test_an_offset_is_found_by_camera_and_touch_and_the_bundle_replanned(capsys, small_plan,
                                                                         tmp_path):  # fmt: skip
    out = tmp_path / "registered"
    code, text, err = run(capsys, "register", CONFIG, small_plan, "--offset", "6,-4,1.2",
                          "--out", out, "--seed", "3", "--json")  # fmt: skip
    assert code == 0, err
    r = json.loads(text)
    est, cam = r["estimated"], r["camera_only"]
    assert abs(est["x_mm"] - 6) < 0.2 and abs(est["y_mm"] + 4) < 0.2 and abs(est["z_mm"]) < 0.2
    assert abs(est["yaw_deg"] - 1.2) < 0.02
    assert abs(est["roll_deg"]) < 0.02 and abs(est["pitch_deg"]) < 0.02
    # The camera alone is millimetres off: the reason for touching.
    assert abs(cam["x_mm"] - 6) < 5 and abs(cam["y_mm"] + 4) < 5 and abs(cam["yaw_deg"] - 1.2) < 1
    assert r["touch_points"] >= 6 and r["fitness"] > 0.8 and r["replanned"] is True
    for key in ("rmse_mm", "time_s"):
        assert key in r
    # The re-planned bundle runs; the robots stand where they stood in the world.
    old, new = load_bundle(small_plan), load_bundle(out)
    D = np.asarray(new.manifest["registration"]["T_nominal_measured"])
    np.testing.assert_allclose(D, offset_pose(6, -4, 1.2), atol=3e-4)
    for robot in ("drape", "grasp1", "grasp2"):
        np.testing.assert_allclose(D @ new.T_mold_robot(robot), old.T_mold_robot(robot),
                                   atol=1e-9)  # fmt: skip
    assert json.loads((out / "registration.json").read_text())["estimated"] == est


@pytest.mark.slow
def test_a_mold_where_it_was_planned_leaves_the_plan_standing(capsys, small_plan, tmp_path):
    out = tmp_path / "registered"
    code, text, err = run(capsys, "register", CONFIG, small_plan, "--out", out, "--json")
    assert code == 0, err
    r = json.loads(text)
    assert r["replanned"] is False
    assert all(abs(r["estimated"][k]) < 0.1 for k in ("x_mm", "y_mm", "z_mm"))
    with np.load(small_plan / "trajectories.npz") as a, np.load(out / "trajectories.npz") as b:
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])
    assert load_bundle(out).manifest["registration"]["replanned"] is False


@pytest.mark.parametrize(("offset", "message"), [
    ("1,2", "give three numbers DX_MM,DY_MM,DYAW_DEG"),
    ("a,b,c", "give three numbers"),
    ("1,nan,0", "must be finite"),
])  # fmt: skip
def test_a_bad_offset_is_one_line_and_exit_2(capsys, tmp_path, offset, message):
    # The offset is read before anything is built: any folder will do as the plan here.
    plan = Path(__file__).resolve().parents[2] / "configs"
    code, _, err = run(capsys, "register", CONFIG, plan, "--offset", offset)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "layup register: error:" in err and message in err


def test_a_plan_that_is_not_a_bundle_is_refused(capsys, tmp_path):
    code, _, err = run(capsys, "register", CONFIG, tmp_path, "--offset", "1,1,0")
    assert code == 2 and "has no plan.json" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_a_mold_moved_beyond_what_the_plan_allows_is_refused_and_nothing_written(
    capsys, small_plan, tmp_path
):
    out = tmp_path / "registered"
    code, _, err = run(capsys, "register", CONFIG, small_plan, "--offset", "50,-50,-14",
                       "--out", out, "--json")  # fmt: skip
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "re-plan" in err and any(r in err for r in ("drape", "grasp1", "grasp2"))
    assert not out.exists()


@pytest.mark.slow
def test_a_run_on_a_misplaced_mold_registers_first_and_completes(small_plan, tmp_path):
    out = tmp_path / "run"
    assert main(["run", str(CONFIG), str(small_plan), "--out", str(out), "--in-process",
                 "--emulated-operator", "--no-camera-check", "--json",
                 "--faults", "mold_misplacement:dx_mm=5,dy_mm=-3,dyaw_deg=1"]) == 0  # fmt: skip
    s = json.loads((out / "summary.json").read_text())
    assert s["state"] == "Complete" and s["steps"] == s["steps_total"]
    assert abs(s["mean_roller_force_n"] - 20.0) <= 2.0
    reg = s["registration"]
    assert reg["replanned"] is True and abs(reg["estimated"]["x_mm"] - 5) < 0.2
    # The run executed the registered bundle, and a resume would too.
    run_json = json.loads((out / "run.json").read_text())
    assert Path(run_json["plan"]) == (out / "plan").resolve()
    assert s["max_ply_deviation_mm"] <= 2.0


@pytest.mark.slow
def test_bench_register_compares_camera_with_camera_and_touch(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # its per-mold results go to out/bench-register
    code, text, err = run(capsys, "bench", "register", "--trials", "2", "--blind", "1",
                          "--molds", "D", "--replans", "0", "--workers", "1", "--json")  # fmt: skip
    assert code == 0, err
    row = json.loads(text)["rows"][0]
    assert row["mold"] == "D" and row["answered"] == 2 and row["false_accepts"] == 0
    assert row["touch_max_mm"] < 0.2 and row["touch_p95_deg"] < 0.02
    assert row["camera_p95_mm"] >= row["touch_p95_mm"]
    assert row["blind_refused"] == "3/3" and row["targets_met"] is True
    assert (tmp_path / "out" / "bench-register" / "D.json").is_file()
