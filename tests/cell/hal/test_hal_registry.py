"""Driver lookup by name: entry points, lazy import, and errors that list the known drivers."""

from __future__ import annotations

from importlib.metadata import EntryPoint

import pytest

from cell.hal import DriverNotFound, DriverNotInstalled, registry


def test_can_drivers_are_registered():
    assert {"can.heater", "can.gripper"} <= set(registry.available())
    from drivers.can.heater import CanHeater

    assert registry.load("can.heater") is CanHeater


def test_typo_suggests_the_right_name():
    with pytest.raises(DriverNotFound, match="did you mean 'can.gripper'.*known drivers: .*can"):
        registry.load("can.griper")


def test_unknown_family():
    with pytest.raises(DriverNotFound, match="unknown driver 'acme.robot'") as info:
        registry.load("acme.robot")
    assert not isinstance(info.value, DriverNotInstalled)


def test_project_family_not_installed(monkeypatch):
    real = registry._entry_points
    monkeypatch.setattr(
        registry, "_entry_points", lambda: {k: v for k, v in real().items() if "pybullet" not in k}
    )
    with pytest.raises(DriverNotInstalled, match="'pybullet.robot' is not installed"):
        registry.load("pybullet.robot")


def test_registered_but_not_importable(monkeypatch):
    ep = EntryPoint("acme.heater", "acme_not_installed.heater:Heater", registry.GROUP)
    monkeypatch.setattr(registry, "_entry_points", lambda: {"acme.heater": ep})
    with pytest.raises(DriverNotInstalled, match="cannot be imported"):
        registry.load("acme.heater")


def test_registered_object_must_be_a_device(monkeypatch):
    ep = EntryPoint("acme.heater", "collections:OrderedDict", registry.GROUP)
    monkeypatch.setattr(registry, "_entry_points", lambda: {"acme.heater": ep})
    with pytest.raises(DriverNotFound, match="not a HAL device class"):
        registry.load("acme.heater")


def test_nothing_is_imported_until_asked(monkeypatch):
    import sys

    monkeypatch.delitem(sys.modules, "drivers.can.gripper", raising=False)
    registry.available()
    assert "drivers.can.gripper" not in sys.modules
    registry.load("can.gripper")
    assert "drivers.can.gripper" in sys.modules
