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
def test_layup_bench_sim_reports_both_renderings(capsys):
    assert main(["bench", "sim", "--seconds", "0.4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["arms"] == 3 and out["physics_hz"] == 1000.0 and out["frames"] >= 2
    assert out["realtime_factor"] > 0 and out["realtime_factor_render_worker"] > 0
    assert 0 < out["ply_share"] + out["render_share"] < 1
