"""``layup sim`` and ``layup bench sim`` end to end on the emulated cell."""

from __future__ import annotations

import json

import pytest

from cell.cli import main


@pytest.mark.slow
def test_layup_sim_json_meets_the_force_target(capsys):
    assert main(["sim", "--json", "--seconds", "1.5", "--seed", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"realtime_factor", "mean_roller_force_n", "force_std_n", "heater_c",
                        "points"}  # fmt: skip
    assert out["mean_roller_force_n"] == pytest.approx(20.0, abs=2.0)
    assert out["force_std_n"] < 2.0
    assert out["heater_c"] == pytest.approx(45.0, abs=0.2)
    assert out["grasped_nodes"] == 2 and out["released_nodes"] == 2
    assert out["lift_m"] > 0.04  # to 6 cm above the corner from fingertips just above it
    assert out["points"] > 100_000


def test_layup_sim_bad_input_is_exit_2(capsys):
    assert main(["sim", "--mold", "nope"]) == 2
    assert "unknown mold" in capsys.readouterr().err
    assert main(["sim", "--seconds", "-1"]) == 2


@pytest.mark.slow
def test_smoke_scenario_is_deterministic_for_a_seed():
    from cell.commands.sim import DEFAULT_CONFIG, run_smoke
    from cell.config import load_config

    config = load_config(DEFAULT_CONFIG)
    runs = [vars(run_smoke(config, "D", 0.6, seed=11)) for _ in range(2)]
    for r in runs:
        for k in ("realtime_factor", "wall_time_s"):
            r.pop(k)
    assert runs[0] == runs[1]


@pytest.mark.slow
def test_layup_bench_sim_reports_the_baseline_and_the_present_settings(capsys):
    assert main(["bench", "sim", "--seconds", "0.4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["arms"] == 3 and out["physics_hz"] == 1000.0 and out["frames"] >= 2
    assert out["realtime_factor"] > 0 and out["realtime_factor_render_worker"] > 0
    assert out["camera"] == "424x240" and out["render_worker"] and out["sleep_at_rest"]
    base = out["settings"]["baseline"]
    assert base["camera"] == "640x480" and not base["render_worker"]
    assert out["speedup_vs_baseline"] == pytest.approx(
        out["realtime_factor"] / base["realtime_factor"], rel=1e-2
    )
    for r in out["settings"].values():
        shares = [r[k] for k in r if k.endswith("_share") and k != "physics_and_control_share"]
        assert sum(shares) == pytest.approx(1.0, abs=1e-3)  # rounded to 4 places
        assert r["physics_us_per_step"] > 0 and r["render_ms_per_frame"] > 0
        assert r["mean_roller_force_n"] == pytest.approx(20.0, abs=2.0)
    assert len(out["load_average_1min"]) == 2


def test_layup_bench_sim_refuses_a_camera_mode_the_d415_lacks(capsys):
    assert main(["bench", "sim", "--camera", "500x300"]) == 2
    assert "D415 depth mode" in capsys.readouterr().err
