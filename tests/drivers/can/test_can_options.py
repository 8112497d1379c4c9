"""Option validation of the CAN drivers: every bad option names itself and the fix."""

from __future__ import annotations

import pytest

from cell.hal import DriverOptionError
from drivers.can.gripper import CanGripper
from drivers.can.heater import CanHeater


@pytest.mark.parametrize(
    ("options", "key", "match"),
    [
        ({"interface": "nosuchbus"}, "interface", "unknown CAN interface"),
        ({"interface": "socketcan", "channel": "nosuchcan7"}, "channel", "does not exist"),
        ({"interface": "virtual", "node_id": 0}, "node_id", "1..63"),
        ({"interface": "virtual", "node_id": 64}, "node_id", "1..63"),
        ({"interface": "virtual", "heartbeat_period_s": 0.001}, "heartbeat_period_s", "must be"),
        (
            {"interface": "virtual", "heartbeat_period_s": 0.1, "response_timeout_s": 0.2},
            "response_timeout_s",
            "shorter than",
        ),
        ({"interface": "socketcan", "channel": "lo", "simulate": True}, "simulate", "virtual"),
        ({"interface": "virtual", "bitrate": -5}, "bitrate", "positive"),
    ],
)
@pytest.mark.parametrize("driver", [CanHeater, CanGripper])
def test_bad_option_is_named(driver, options, key, match):
    options = {"channel": "x", **options}
    with pytest.raises(DriverOptionError, match=match) as info:
        driver("dev", **options)
    assert info.value.key == key


def test_unknown_option_lists_the_valid_ones():
    with pytest.raises(DriverOptionError, match="valid options: .*heartbeat_period_s") as info:
        CanHeater.from_options("heater", {"interface": "virtual", "hartbeat": 1})
    assert info.value.key == "hartbeat"


def test_from_options_builds_an_unconnected_driver():
    h = CanHeater.from_options("heater", {"interface": "virtual", "channel": "opts", "node_id": 5})
    assert h.node.options.node_id == 5
    h.close()  # never configured: closing is still harmless
