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
    assert out["lift_m"] > 0.05
    assert out["points"] > 100_000


def test_layup_sim_bad_input_is_exit_2(capsys):
    assert main(["sim", "--mold", "nope"]) == 2
    assert "unknown mold" in capsys.readouterr().err
    assert main(["sim", "--seconds", "-1"]) == 2
