"""The cell configuration: the shipped files load, and every kind of mistake is one clear
ConfigError naming the key at fault."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from cell.config import (
    ConfigError,
    DriverUnavailable,
    build_cell,
    build_device,
    load_config,
    parse_config,
)
from cell.hal import HeaterLimits, RobotLimits, registry
from plans.errors import LayupError

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def base() -> dict:
    """A complete, valid cell, with the CAN devices simulated on a virtual bus."""
    return yaml.safe_load((CONFIGS / "sim-can.yaml").read_text())


def parse(doc: dict):
    return parse_config(yaml.safe_dump(doc, sort_keys=False), source="test.yaml")


def fails(doc: dict, key: str, *fragments: str) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse(doc)
    assert info.value.key == key, str(info.value)
    for f in fragments:
        assert f in str(info.value)
    assert "\n" not in str(info.value)
    return info.value


@pytest.fixture
def without_pybullet(monkeypatch):
    """Hide the PyBullet drivers, as on a machine where they are not installed."""
    real = registry._entry_points
    monkeypatch.setattr(
        registry,
        "_entry_points",
        lambda: {n: ep for n, ep in real().items() if not n.startswith("pybullet.")},
    )


@pytest.mark.parametrize("name", ["sim.yaml", "sim-can.yaml", "cell.example.yaml"])
def test_shipped_configs_load(name):
    cfg = load_config(CONFIGS / name)
    assert len(cfg.of_kind("robot")) == 3
    assert {d.role for d in cfg.of_kind("robot")} == {"draping", "grasping"}
    assert len(cfg.of_kind("gripper")) == 2 and cfg.of_kind("heater") and cfg.of_kind("camera")


def test_sim_can_uses_can_drivers_for_heater_and_grippers():
    cfg = load_config(CONFIGS / "sim-can.yaml")
    for spec in cfg.of_kind("gripper") + cfg.of_kind("heater"):
        assert spec.driver.startswith("canopen.")
        assert spec.options["interface"] == "virtual" and spec.options["simulate"] is True
    assert all(
        d.driver.startswith("pybullet.") for d in load_config(CONFIGS / "sim.yaml").devices.values()
    )


def test_robot_limits_are_converted_to_si_once():
    spec = parse(base()).devices["drape_robot"]
    lim = spec.limits
    assert isinstance(lim, RobotLimits)
    np.testing.assert_allclose(np.degrees(lim.max_speed_rad_s), [85, 85, 100, 75, 130, 135, 135])
    np.testing.assert_allclose(np.degrees(lim.joint_upper_rad), [170, 120, 170, 120, 170, 120, 175])
    np.testing.assert_allclose(lim.max_torque_nm, [320, 320, 176, 176, 110, 40, 40])
    assert (lim.stiffness_min_n_m, lim.stiffness_max_n_m) == (1500, 3000)


def test_per_robot_limits_tighten_the_shared_block():
    doc = base()
    doc["devices"]["drape_robot"]["limits"] = {"max_contact_force_n": 25}
    cfg = parse(doc)
    assert cfg.devices["drape_robot"].limits.max_contact_force_n == 25
    assert cfg.devices["grasp_robot_left"].limits.max_contact_force_n == 35


def test_yaw_pose_and_matrix_pose():
    doc = base()
    T = parse(doc).devices["drape_robot"].T_world_device
    np.testing.assert_allclose(T[:3, 3], [0.0, -0.75, 0.0])
    np.testing.assert_allclose(T[:3, 0], [0.0, 1.0, 0.0], atol=1e-12)  # yaw 90: x -> y
    doc["devices"]["drape_robot"]["T_world_robot"] = np.eye(4).tolist()
    np.testing.assert_allclose(parse(doc).devices["drape_robot"].T_world_device, np.eye(4))
    cam = parse(doc).devices["camera"]
    np.testing.assert_allclose(cam.T_world_device[:3, 2], [0, 0, -1], atol=1e-12)  # looks down
    assert cam.intrinsics.width == 640
    assert cam.intrinsics.fx == pytest.approx(320 / math.tan(math.radians(32.5)))


# -- mistakes ------------------------------------------------------------------------------


def test_unknown_top_level_key():
    doc = base()
    doc["robot_limit"] = {}
    fails(doc, "robot_limit", "did you mean 'robot_limits'")


def test_unknown_device_key():
    doc = base()
    doc["devices"]["heater"]["setpoint"] = 45
    fails(doc, "devices.heater.setpoint", "valid keys here", "limits")


def test_unknown_limit_key():
    doc = base()
    doc["devices"]["heater"]["limits"]["max_c"] = 45
    fails(doc, "devices.heater.limits.max_c", "max_setpoint_c")


def test_missing_heater():
    doc = base()
    del doc["devices"]["heater"]
    fails(doc, "devices", "no heater", "kind: heater")


def test_missing_grasping_robot():
    doc = base()
    del doc["devices"]["grasp_robot_right"]
    doc["devices"]["gripper_right"]["mounted_on"] = "grasp_robot_left"
    fails(doc, "devices", "2 grasping robot(s), found 1")


def test_gripper_on_a_robot_that_does_not_exist():
    doc = base()
    doc["devices"]["gripper_left"]["mounted_on"] = "grasp_robot_middle"
    fails(doc, "devices.gripper_left.mounted_on", "grasp_robot_left")


def test_grasping_robot_without_gripper():
    doc = base()
    doc["devices"]["gripper_right"]["mounted_on"] = "grasp_robot_left"
    fails(doc, "devices", "'grasp_robot_right' has no gripper")


def test_speed_above_datasheet_is_refused():
    doc = base()
    doc["robot_limits"]["max_speed_deg_s"][2] = 120
    fails(doc, "robot_limits.max_speed_deg_s", "joint 3 is 120", "(0, 100]", "never loosen")


def test_per_robot_limit_out_of_range_names_the_robot():
    doc = base()
    doc["devices"]["drape_robot"]["limits"] = {"max_torque_nm": [320, 320, 176, 176, 110, 40, 50]}
    fails(doc, "devices.drape_robot.limits.max_torque_nm", "joint 7 is 50")


@pytest.mark.parametrize(
    ("key", "value", "fragment"),
    [
        ("stiffness_n_m", [1000, 3000], "within [1500, 3000]"),
        ("stiffness_n_m", [2500, 2000], "[min, max]"),
        ("max_contact_force_n", 80, "out of range"),
        ("joint_range_deg", [170, 120, 170], "list of 7"),
        ("joint_range_deg", [170, 120, 170, 120, 170, 120, -5], "joint 7"),
        ("workspace_m", {"lower": [0, 0, 1], "upper": [1, 1, 0.5]}, "lower must be below"),
        ("model", "ur5e", "unknown robot model"),
    ],
)
def test_limits_out_of_range(key, value, fragment):
    doc = base()
    doc["robot_limits"][key] = value
    fails(doc, f"robot_limits.{key}", fragment)


def test_heater_limits_out_of_range():
    doc = base()
    doc["devices"]["heater"]["limits"] = {"min_setpoint_c": 50, "max_setpoint_c": 40}
    fails(doc, "devices.heater.limits", "min_setpoint_c < max_setpoint_c")


def test_bad_pose():
    doc = base()
    doc["devices"]["drape_robot"]["T_world_robot"] = [
        [2, 0, 0, 0],
        [0, 1, 0, 0],
        [0, 0, 1, 0],
        [0, 0, 0, 1],
    ]
    fails(doc, "devices.drape_robot.T_world_robot", "rotation")
    doc["devices"]["drape_robot"]["T_world_robot"] = {"xyz_mm": [0, 0, 0]}
    fails(doc, "devices.drape_robot.T_world_robot.xyz_mm", "xyz_m")


def test_bad_kind_and_role():
    doc = base()
    doc["devices"]["heater"]["kind"] = "blower"
    fails(doc, "devices.heater.kind", "robot, gripper, heater, camera")
    doc = base()
    doc["devices"]["drape_robot"]["role"] = "pressing"
    fails(doc, "devices.drape_robot.role", "draping, grasping")


def test_duplicate_keys_are_refused():
    text = (CONFIGS / "sim-can.yaml").read_text().replace("name: sim-can", "name: a\nname: b")
    with pytest.raises(ConfigError, match="duplicate key 'name'"):
        parse_config(text)


def test_not_yaml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="line 1"):
        parse_config("devices: [unclosed")
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="empty"):
        parse_config("")


def test_config_errors_are_layup_errors():
    assert issubclass(ConfigError, LayupError) and issubclass(DriverUnavailable, ConfigError)


# -- building devices ----------------------------------------------------------------------


def test_unknown_driver_is_refused_when_built_not_when_parsed():
    doc = base()
    doc["devices"]["heater"]["driver"] = "can.heatr"
    cfg = parse(doc)  # parsing does not need the driver
    with pytest.raises(ConfigError, match="did you mean 'can.heater'") as info:
        build_device(cfg.devices["heater"])
    assert info.value.key == "devices.heater.driver"
    assert not isinstance(info.value, DriverUnavailable)


def test_driver_of_a_project_family_not_installed(without_pybullet):
    cfg = parse(base())
    with pytest.raises(DriverUnavailable, match="not installed") as info:
        build_device(cfg.devices["camera"])
    assert info.value.key == "devices.camera.driver"


def test_driver_of_the_wrong_kind():
    doc = base()
    doc["devices"]["heater"]["driver"] = "can.gripper"
    with pytest.raises(ConfigError, match="makes a gripper, but this device is a heater"):
        build_device(parse(doc).devices["heater"])


def test_can_channel_that_does_not_exist():
    doc = base()
    doc["devices"]["heater"]["options"] = {
        "interface": "socketcan",
        "channel": "can9",
        "node_id": 16,
    }
    with pytest.raises(ConfigError, match="'can9' does not exist") as info:
        build_device(parse(doc).devices["heater"])
    assert info.value.key == "devices.heater.options.channel"


def test_unknown_driver_option():
    doc = base()
    doc["devices"]["heater"]["options"]["node"] = 3
    with pytest.raises(ConfigError, match="no option 'node'") as info:
        build_device(parse(doc).devices["heater"])
    assert info.value.key == "devices.heater.options.node"


def test_drivers_get_the_cell_context_they_ask_for():
    cfg = parse(base())
    robot = cfg.devices["grasp_robot_left"].context()
    assert robot["role"] == "grasping" and robot["T_world_robot"].shape == (4, 4)
    assert cfg.devices["gripper_left"].context()["mounted_on"] == "grasp_robot_left"
    cam = cfg.devices["camera"].context()
    assert set(cam) == {"T_world_camera", "intrinsics"}


def test_built_can_device_gets_its_limits():
    doc = base()
    doc["devices"]["heater"]["limits"] = {"max_setpoint_c": 50}
    heater = build_device(parse(doc).devices["heater"])
    assert heater.limits == HeaterLimits(min_setpoint_c=15.0, max_setpoint_c=50.0)
    heater.close()


def test_build_cell_closes_what_it_built_when_one_device_fails(monkeypatch, without_pybullet):
    import cell.config as cc
    from cell.hal import State

    doc = base()
    # CAN devices first, so that some are built before a PyBullet one is found missing.
    order = ["heater", "gripper_left", "gripper_right"]
    doc["devices"] = {
        **{n: doc["devices"][n] for n in order},
        **{n: d for n, d in doc["devices"].items() if n not in order},
    }
    built = []
    real = cc.build_device

    def spy(spec, **kwargs):
        device = real(spec, **kwargs)
        built.append(device)
        return device

    monkeypatch.setattr(cc, "build_device", spy)
    with pytest.raises(DriverUnavailable):
        build_cell(parse(doc))
    assert len(built) == 3 and all(d.state is State.CLOSED for d in built)
