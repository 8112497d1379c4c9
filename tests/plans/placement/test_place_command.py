import json

import pytest

from cell.cli import main
from plans.robot.capability import default_cache_path


@pytest.fixture()
def cached_small_map(cmap, tmp_path, monkeypatch):
    """The placement command loads the map from the cache; point the cache at a small one."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    path = default_cache_path()
    path.parent.mkdir(parents=True)
    cmap.save(path)
    return path


def test_place_writes_three_verified_placements_and_a_picture(cached_small_map, tmp_path,
                                                              capsys):
    out = tmp_path / "out"
    # --band: the grasping robots for the whole height band, no grasp plan (the default
    # plans one; the demo's test runs that path).
    code = main(["place", "--mold", "D", "--band", "--json", "--out", str(out), "--seed", "3"])
    assert code == 0
    s = json.loads(capsys.readouterr().out)
    for name in ("drape", "grasp1", "grasp2"):
        r = s["robots"][name]
        for key in ("x_m", "y_m", "yaw_deg", "z_m", "waypoints", "verified",
                    "min_manipulability", "max_joint_speed_ratio", "max_torque_ratio"):
            assert key in r
        assert r["verified"] is True and r["waypoints"] > 0
        assert 0.0 < r["max_torque_ratio"] < 1.0
    assert s["robots"]["drape"]["max_joint_speed_ratio"] < 1.0
    assert s["time_to_first_s"] > 0.0 and s["samples_tried"] >= 1
    assert {p.name for p in out.iterdir()} == {"placements.json", "joint_paths.npz", "layout.png"}


def test_plan_grasps_and_a_grasp_plan_together_exit_2(tmp_path, capsys):
    plan = tmp_path / "grasp.json"
    plan.write_text("{}")
    out = tmp_path / "never"
    argv = ["place", "--mold", "D", "--plan-grasps", "--grasp-plan", str(plan), "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not more" in err[0]
    assert not out.exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["place", "--mold", "D", "--time-limit", "-1"],
        ["place", "--mold", "D", "--grasp-plan", "/nonexistent/grasp.json"],
        ["place"],
        ["place", "--mold", "D", "--plan-grasps", "--grasp-time-limit", "0"],
        ["place", "--mold", "D", "--band", "--plan-grasps"],
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(argv, tmp_path, capsys):
    out = tmp_path / "never"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("layup place: error:")
    assert not out.exists()


@pytest.mark.slow
def test_place_plans_the_grasps_by_default(cached_small_map, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["place", "--mold", "A", "--json", "--out", str(out), "--grasp-time-limit", "10"])
    assert code == 0
    s = json.loads(capsys.readouterr().out)
    assert all(r["verified"] for r in s["robots"].values())
    assert s["grasp"]["stages"] == 4 and s["layout"]["keepout_margin_mm"] == 5.0
    assert {"grasp.json", "grasp.png", "energy.png", "placements.json"} <= {
        p.name for p in out.iterdir()
    }
    saved = json.loads((out / "placements.json").read_text())
    assert saved["layout"] == s["layout"] and saved["retries"] == s["retries"]
