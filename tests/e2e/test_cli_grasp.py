import json

import pytest

from cell.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_time_limit_zero_is_refused(capsys, tmp_path):
    code, _, err = run(capsys, "grasp", "--mold", "D", "--time-limit", "0",
                       "--out", str(tmp_path / "o"))
    assert code == 2 and "--time-limit must be positive" in err
    assert not (tmp_path / "o").exists()


def test_stages_that_leave_no_grasp_point(capsys, tmp_path):
    # stage 1 conforms the whole -x half, grasp1's only edge: nothing left to hold in stage 2
    job = tmp_path / "job.yaml"
    job.write_text(
        "mold: {builtin: D}\n"
        "ply: {width_mm: 240, length_mm: 240, link_mm: 15}\n"
        "expert:\n"
        "  stages:\n"
        "    - {polygon_mm: [[-200, -200], [-1, -200], [-1, 200], [-200, 200]]}\n"
        "    - {polygon_mm: [[-200, -200], [200, -200], [200, 200], [-200, 200]]}\n"
    )
    code, _, err = run(capsys, "grasp", str(job), "--out", str(tmp_path / "o"))
    assert code == 2, err
    assert "stage 2 leaves no grasp point for grasp1" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_bench_grasp_rejects_unknown_molds(capsys):
    code, _, err = run(capsys, "bench", "grasp", "--molds", "A,Q")
    assert code == 2 and "not Q" in err


def test_bench_grasp_rejects_no_workers(capsys):
    code, out, err = run(capsys, "bench", "grasp", "--molds", "A", "--workers", "0")
    assert code == 2 and "--workers must be at least 1" in err and not out


@pytest.mark.slow
def test_bench_grasp_rows_compare_ours_with_brute_force(capsys):
    code, out, err = run(capsys, "bench", "grasp", "--molds", "A", "--json")
    assert code == 0, err
    rows = json.loads(out)
    assert [r["robot"] for r in rows] == ["grasp1", "grasp2"]
    for r in rows:
        assert r["mold"] == "A"
        assert r["our_nodes"] < r["bf_nodes"]
        assert r["our_cost"] <= 1.01 * r["bf_cost"]
        assert r["heuristic_initial_cost"] < r["random_initial_cost"]
        assert 0.0 < r["our_time_s"] and 0.0 < r["bf_time_s"]
        # One reference for the whole run, to read its times against.
        assert r["reference_s"] == rows[0]["reference_s"] > 0.0


def test_grasp_on_a_small_job(capsys, tmp_path):
    job = tmp_path / "small.yaml"
    job.write_text(
        "mold: {builtin: sphere}\n"
        "ply: {width_mm: 80, length_mm: 80, link_mm: 10}\n"
        "expert: {stages: 3, band_origin: partition}\n"
    )
    code, out, err = run(capsys, "grasp", str(job), "--out", str(tmp_path / "o"), "--json",
                         "--time-limit", "20", "--workers", "1")
    assert code == 0, err
    s = json.loads(out)
    assert [r["name"] for r in s["robots"]] == ["grasp1", "grasp2"]
    for r in s["robots"]:
        assert r["nodes_evaluated"] <= r["nodes_total"]
        assert r["cost"] <= r["initial_cost"]
    plan = json.loads((tmp_path / "o" / "grasp.json").read_text())
    assert len(plan["robots_plan"][0]["stages"]) == 3
    limit = plan["settings"]["max_link_strain"]
    for robot in plan["robots_plan"]:
        for st in robot["stages"]:
            if st["action"] in ("release", "released"):
                # let go: nothing to hold, nothing for the placement to reach
                assert st["grasp_point"] is None and st["location_m"] is None
            else:
                assert len(st["location_m"]) == 3 and st["max_link_strain"] <= limit
    assert all(c["max_link_strain"] <= limit for c in plan["combined"])
    for name in ("grasp.png", "energy.png", "drape.png", "drape.npz"):
        assert (tmp_path / "o" / name).stat().st_size > 1000
