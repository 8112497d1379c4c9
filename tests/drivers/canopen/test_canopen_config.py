"""Bad configuration of the CANopen drivers: each is named (option and fix) before any device
is contacted, and ``layup cell check`` turns it, or a device that does not come up, into one
line and exit code 2."""

from __future__ import annotations

import json
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
import yaml

from cell import cli
from cell.hal import DriverOptionError, registry
from drivers.canopen.gripper import CanOpenGripper
from drivers.canopen.heater import CanOpenHeater
from drivers.canopen.options import EDS_DIR

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "cell" / "hal"))  # memory_devices


def eds_without(tmp_path, name, section) -> Path:
    """A copy of a shipped EDS with one object (``[2000]`` and its ``[2000subN]``) removed."""
    out, skip = [], False
    for line in (EDS_DIR / name).read_text().splitlines():
        if line.startswith("["):
            skip = line[1:].upper().startswith(section.upper())
        if not skip:
            out.append(line)
    path = tmp_path / f"broken-{name}"
    path.write_text("\n".join(out))
    return path


@pytest.mark.parametrize(
    ("options", "key", "match"),
    [
        ({"node_id": 0}, "node_id", "1..127"),
        ({"node_id": 128}, "node_id", "1..127"),
        ({"node_id": True}, "node_id", "1..127"),
        ({"eds": "nosuch.eds"}, "eds", "EDS file 'nosuch.eds' not found"),
        ({"eds": "/nowhere/dev.eds"}, "eds", "not found"),
        ({"heartbeat_consumer_s": 0.001}, "heartbeat_consumer_s", "must be in"),
        ({"interface": "nosuchbus"}, "interface", "unknown CAN interface"),
        ({"interface": "socketcan", "channel": "nosuchcan7"}, "channel", "does not exist"),
        ({"interface": "socketcan", "channel": "lo", "simulate": True}, "simulate", "virtual"),
        ({"bitrate": -5}, "bitrate", "positive"),
    ],
)
@pytest.mark.parametrize("driver", [CanOpenHeater, CanOpenGripper])
def test_bad_option_is_named(driver, options, key, match):
    options = {"interface": "virtual", "channel": "x", **options}
    with pytest.raises(DriverOptionError, match=match) as info:
        driver("dev", **options)
    assert info.value.key == key


@pytest.mark.parametrize(
    ("driver", "eds", "section", "missing"),
    [
        (CanOpenHeater, "layup-heater-cia404.eds", "7130", "0x7130:01"),
        (CanOpenHeater, "layup-heater-cia404.eds", "1A00", "0x1A00:00"),
        (CanOpenGripper, "layup-gripper-cia401.eds", "2100", "0x2100:01"),
        (CanOpenGripper, "layup-gripper-cia401.eds", "6206", "0x6206:01"),
    ],
)
def test_an_eds_lacking_a_needed_object_is_refused(tmp_path, driver, eds, section, missing):
    path = eds_without(tmp_path, eds, section)
    with pytest.raises(DriverOptionError, match=f"lacks object {missing}") as info:
        driver("dev", interface="virtual", channel="x", eds=str(path))
    assert info.value.key == "eds"


def test_the_heater_eds_is_not_a_gripper_eds():
    with pytest.raises(DriverOptionError, match="lacks object 0x6000:01"):
        CanOpenGripper("g", interface="virtual", channel="x", eds="layup-heater-cia404.eds")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # canopen's parser warns on it
def test_an_unreadable_eds_is_refused(tmp_path):
    bad = tmp_path / "bad.eds"
    bad.write_text("[1000]\nObjectType=banana\n")
    with pytest.raises(DriverOptionError, match="cannot be read") as info:
        CanOpenHeater("h", interface="virtual", channel="x", eds=str(bad))
    assert info.value.key == "eds"


# -- layup cell check ----------------------------------------------------------------------


@pytest.fixture
def memory_pybullet(monkeypatch):
    """Stand the in-memory devices in for the PyBullet drivers, through the real registry."""
    real = registry._entry_points

    def eps():
        found = dict(real())
        for kind, cls in [("robot", "MemoryRobot"), ("camera", "MemoryCamera")]:
            name = f"pybullet.{kind}"
            found[name] = EntryPoint(name, f"memory_devices:{cls}", registry.GROUP)
        return found

    monkeypatch.setattr(registry, "_entry_points", eps)


def check(capsys, tmp_path, edit=None):
    doc = yaml.safe_load((CONFIGS / "sim-can.yaml").read_text())
    if edit is not None:
        edit(doc)
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    code = cli.main(["cell", "check", str(path), "--json"])
    out, err = capsys.readouterr()
    return code, out, err


def heater_options(doc, **changes):
    doc["devices"]["heater"]["options"].update(changes)


def test_sim_can_passes(capsys, tmp_path, memory_pybullet):
    code, out, err = check(capsys, tmp_path)
    rows = {r["name"]: r for r in json.loads(out)["devices"]}
    assert code == 0, err
    for name in ("gripper_left", "gripper_right", "heater"):
        assert rows[name]["ok"] and "CiA 40" in rows[name]["detail"], rows[name]


@pytest.mark.parametrize(
    ("edit", "fragment"),
    [
        (lambda d: heater_options(d, node_id=0x80), "devices.heater.options.node_id: CANopen"),
        (
            lambda d: heater_options(d, eds="heater-v2.eds"),
            "devices.heater.options.eds: EDS file 'heater-v2.eds' not found",
        ),
        (
            lambda d: d["devices"]["gripper_left"]["options"].update(eds="layup-heater-cia404.eds"),
            "devices.gripper_left.options.eds: EDS file 'layup-heater-cia404.eds' lacks object",
        ),
    ],
)
def test_bad_configuration_is_one_line_and_exit_2(
    capsys, tmp_path, memory_pybullet, edit, fragment
):
    code, out, err = check(capsys, tmp_path, edit)
    assert code == 2 and out == ""  # refused before any device was contacted
    assert err.count("\n") == 1 and fragment in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("edit", "detail"),
    [
        # A node id where no device answers (a wrong id on a real bus looks just like this).
        (
            lambda d: heater_options(d, simulate=False, node_id=0x2A, connect_timeout_s=0.1),
            "node 0x2a on virtual:layup-sim-can sent no boot-up",
        ),
        # A device that is on the bus but never boots.
        (
            lambda d: heater_options(d, simulator={"boots": False}, connect_timeout_s=0.1),
            "sent no boot-up within 0.1 s",
        ),
    ],
)
def test_a_device_that_does_not_come_up_fails_its_row_one_line_exit_2(
    capsys, tmp_path, memory_pybullet, edit, detail
):
    code, out, err = check(capsys, tmp_path, edit)
    rows = {r["name"]: r for r in json.loads(out)["devices"]}
    assert not rows["heater"]["ok"] and detail in rows["heater"]["detail"], rows["heater"]
    assert "DeviceTimeout" in rows["heater"]["detail"]
    assert rows["gripper_left"]["ok"] and rows["gripper_right"]["ok"]
    assert code == 2 and err.count("\n") == 1 and "1 of 7 devices failed: heater" in err
    assert "Traceback" not in err
