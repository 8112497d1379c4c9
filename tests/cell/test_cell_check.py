"""``layup cell check``: the table and JSON reports, and exit codes for good and bad cells."""

from __future__ import annotations

import json
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
import yaml

from cell import cli
from cell.hal import registry

HERE = Path(__file__).resolve().parent
CONFIGS = HERE.parents[1] / "configs"
sys.path.insert(0, str(HERE / "hal"))  # memory_devices, for a cell whose every driver exists


def run(capsys, *args):
    code = cli.main(["cell", "check", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def write(tmp_path, doc) -> Path:
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def sim_can() -> dict:
    return yaml.safe_load((CONFIGS / "sim-can.yaml").read_text())


@pytest.fixture
def without_pybullet(monkeypatch):
    """Hide the PyBullet drivers, as on a machine where they are not installed."""
    real = registry._entry_points
    monkeypatch.setattr(
        registry,
        "_entry_points",
        lambda: {n: ep for n, ep in real().items() if not n.startswith("pybullet.")},
    )


@pytest.fixture
def memory_pybullet(monkeypatch):
    """Stand the in-memory devices in for the PyBullet drivers, through the real registry."""
    real = registry._entry_points

    def eps():
        found = dict(real())
        for kind, cls in [("robot", "MemoryRobot"), ("camera", "MemoryCamera"),
                          ("gripper", "MemoryGripper"), ("heater", "MemoryHeater")]:  # fmt: skip
            name = f"pybullet.{kind}"
            found[name] = EntryPoint(name, f"memory_devices:{cls}", registry.GROUP)
        return found

    monkeypatch.setattr(registry, "_entry_points", eps)


def test_sim_can_checks_the_can_devices_against_their_simulators(capsys, without_pybullet):
    code, out, err = run(capsys, CONFIGS / "sim-can.yaml", "--json")
    rows = {r["name"]: r for r in json.loads(out)["devices"]}
    assert set(rows) == {"drape_robot", "grasp_robot_left", "grasp_robot_right", "gripper_left",
                         "gripper_right", "heater", "camera"}  # fmt: skip
    for name in ("gripper_left", "gripper_right", "heater"):
        assert rows[name]["ok"], rows[name]["detail"]
        assert "simulated" in rows[name]["detail"]
    assert set(rows["heater"]) == {"name", "kind", "driver", "ok", "detail"}
    assert rows["heater"]["kind"] == "heater" and rows["heater"]["driver"] == "canopen.heater"
    # Until the PyBullet drivers are installed their rows say so, and the check fails.
    for name in ("drape_robot", "camera"):
        assert not rows[name]["ok"] and "not installed" in rows[name]["detail"]
    assert code == 2 and err.count("\n") == 1 and "4 of 7 devices failed" in err


def test_whole_cell_passes_when_every_driver_is_there(capsys, memory_pybullet):
    code, out, err = run(capsys, CONFIGS / "sim-can.yaml", "--json")
    rows = json.loads(out)["devices"]
    assert code == 0, err
    assert all(r["ok"] for r in rows), rows
    code, out, _ = run(capsys, CONFIGS / "sim.yaml")
    assert code == 0 and "drape_robot" in out and "FAIL" not in out


@pytest.mark.parametrize("name", ["sim.yaml", "sim-can.yaml"])
def test_shipped_sim_configs_pass_with_the_installed_pybullet_drivers(capsys, name):
    if "pybullet.robot" not in registry.available():
        pytest.skip("the PyBullet drivers are not installed")
    code, out, err = run(capsys, CONFIGS / name, "--json")
    rows = json.loads(out)["devices"]
    assert code == 0, err
    assert len(rows) == 7 and all(r["ok"] for r in rows), rows


def test_a_silent_device_fails_its_row_and_the_others_are_still_checked(
    capsys, tmp_path, memory_pybullet
):
    doc = sim_can()
    opts = doc["devices"]["heater"]["options"]
    opts.update(simulate=False, channel="nobody-listens", connect_timeout_s=0.1)
    code, out, err = run(capsys, write(tmp_path, doc), "--json")
    rows = {r["name"]: r for r in json.loads(out)["devices"]}
    assert not rows["heater"]["ok"] and "DeviceTimeout" in rows["heater"]["detail"]
    assert rows["gripper_left"]["ok"] and rows["camera"]["ok"]
    assert code == 2 and "1 of 7 devices failed: heater" in err


@pytest.mark.parametrize(
    ("edit", "fragment"),
    [
        (lambda d: d["devices"]["heater"].update(driver="can.heatr"), "unknown driver 'can.heatr'"),
        (lambda d: d["devices"].pop("camera"), "the cell has no camera"),
        (
            lambda d: d["robot_limits"].update(max_speed_deg_s=[85, 85, 100, 75, 130, 135, 200]),
            "robot_limits.max_speed_deg_s: joint 7 is 200",
        ),  # fmt: skip
        (
            lambda d: d["devices"]["heater"].update(
                options={"interface": "socketcan", "channel": "can9", "node_id": 16}
            ),
            "devices.heater.options.channel: CAN channel 'can9' does not exist",
        ),  # fmt: skip
        (lambda d: d["devices"]["heater"].update(heat=1), "devices.heater.heat: unknown key"),
    ],
)
def test_bad_configuration_is_one_line_and_exit_2(capsys, tmp_path, edit, fragment):
    doc = sim_can()
    edit(doc)
    code, out, err = run(capsys, write(tmp_path, doc), "--json")
    assert code == 2
    assert out == ""  # nothing was checked: no device was contacted
    assert err.count("\n") == 1 and fragment in err and "Traceback" not in err


def test_help(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["cell", "check", "--help"])
    assert info.value.code == 0
    assert "--json" in capsys.readouterr().out
