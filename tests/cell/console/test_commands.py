"""Console commands: refused with the reason when the state does not allow them, malformed
ones refused with a clear message, and the console's input in front of the run's."""

from __future__ import annotations

import pytest

from cell.console.commands import CommandError, ConsoleInput, check_command
from cell.execution.operator import OperatorCommand, OperatorInput


def status(state="Execute", **kw):
    s = {"running": True, "state": state, "intervention": None, "attended": True,
         "devices": [{"kind": "heater", "state": "active"}],
         "heater": {"min_setpoint_c": 15.0, "max_setpoint_c": 60.0}}
    s.update(kw)
    return s


IV = {"id": 1, "kind": "slip"}


@pytest.mark.parametrize("name, state, message", [
    ("start", "Held", "Start is not allowed in Held (allowed there: Unhold, Stop, Abort)"),
    ("unhold", "Execute", "Unhold is not allowed in Execute"),
    ("clear", "Held", "Clear is not allowed in Held"),
    ("hold", "Holding", "Hold is not allowed in Holding"),
    ("acknowledge", "Held", "Acknowledge needs an open intervention"),
])
def test_a_command_the_state_does_not_allow_is_refused_with_the_reason(name, state, message):
    with pytest.raises(CommandError, match=message.replace("(", r"\(").replace(")", r"\)")) as e:
        check_command(name, {}, status(state))
    assert e.value.status_code == 409


def test_unhold_needs_the_intervention_acknowledged_first():
    with pytest.raises(CommandError, match="intervention 1 .slip. acknowledged first"):
        check_command("unhold", {}, status("Held", intervention=IV))
    assert check_command("unhold", {}, status("Held")).name == "unhold"


def test_nothing_is_commanded_once_the_run_ended():
    with pytest.raises(CommandError, match="not executing .it ended in Complete") as e:
        check_command("reset", {}, status("Complete", running=False))
    assert e.value.status_code == 409


@pytest.mark.parametrize("name, args, message", [
    ("fly", {}, "unknown command 'fly'; known: reset, start"),
    (3, {}, "unknown command 3"),
    ("hold", {"now": True}, "hold takes no arguments; not 'now'"),
    ("hold", [1], "args must be an object"),
    ("shift", {"robot": "drape"}, "robot must be grasp1 or grasp2"),
    ("shift", {"robot": "grasp1", "dx_m": "5"}, "dx_m must be a finite number"),
    ("shift", {"robot": "grasp1", "dx_m": True}, "dx_m must be a finite number"),
    ("shift", {"robot": "grasp1", "dz_m": float("nan")}, "dz_m must be a finite number"),
    ("shift", {"robot": "grasp1", "dy_m": 0.2}, r"beyond \+-0.05 m"),
    ("shift", {"robot": "grasp1", "dx_mm": 5}, "shift takes robot, dx_m, dy_m, dz_m; not 'dx_mm'"),
    ("heater", {}, "give setpoint_c"),
    ("heater", {"setpoint_c": 99}, r"outside the heater's \[15, 60\] C"),
])
def test_malformed_commands_are_refused_with_a_clear_message(name, args, message):
    with pytest.raises(CommandError, match=message) as e:
        check_command(name, args, status("Held", intervention=IV))
    assert e.value.status_code == 422


def test_well_formed_commands_pass_in_si_units():
    c = check_command("Shift", {"robot": "grasp2", "dx_m": 0.005, "dz_m": -0.002},
                      status("Held", intervention=IV))
    assert c == OperatorCommand("shift", {"robot": "grasp2", "dx_m": 0.005, "dy_m": 0.0,
                                          "dz_m": -0.002})
    assert check_command("heater", {"setpoint_c": 45}, status()).args == {"setpoint_c": 45.0}
    assert check_command("estop", None, status("Aborted")).name == "estop"
    assert check_command("hold", None, status()).name == "hold"


def test_the_heater_must_be_active_for_a_set_point():
    s = status(devices=[{"kind": "heater", "state": "inactive"}])
    with pytest.raises(CommandError, match="the heater is inactive") as e:
        check_command("heater", {"setpoint_c": 45}, s)
    assert e.value.status_code == 409


class FakeJournal:
    def __init__(self):
        self.events = []

    def event(self, **fields):
        self.events.append(fields)


def test_an_emergency_stop_goes_first_and_discards_what_was_queued():
    ci = ConsoleInput(OperatorInput(), attended=True)
    ci.journal = FakeJournal()
    ci.send(OperatorCommand("unhold"))
    ticket = ci.send(OperatorCommand("estop"))
    assert ci.handed < ticket
    assert ci.poll(0.0) == [OperatorCommand("abort")]
    assert ci.handed == ticket
    assert [e["what"] for e in ci.journal.events] == ["estop", "refused"]
    assert ci.journal.events[1]["command"] == "unhold"
    assert ci.poll(0.1) == []


def test_an_attended_run_waits_until_released():
    ci = ConsoleInput(OperatorInput(), attended=True)
    assert not ci.exhausted
    ci.send(OperatorCommand("release"))
    assert ci.exhausted and not ci.attended
    assert ConsoleInput(OperatorInput([OperatorCommand("hold", at_s=5.0)])).exhausted is False


def test_a_heater_set_point_is_checked_again_on_the_live_device():
    from cell.hal import State

    class Heater:
        state = State.INACTIVE

        class limits:  # noqa: N801
            min_setpoint_c, max_setpoint_c = 15.0, 60.0

    ci = ConsoleInput(OperatorInput())
    ci.journal, ci.heater = FakeJournal(), Heater()
    ci.send(OperatorCommand("heater", {"setpoint_c": 45.0}))
    assert ci.poll(0.0) == []
    assert ci.journal.events == [{"what": "refused", "command": "heater",
                                  "reason": "the heater is inactive"}]
    Heater.state = State.ACTIVE
    ci.send(OperatorCommand("heater", {"setpoint_c": 45.0}))
    assert ci.poll(0.0) == [OperatorCommand("heater", {"setpoint_c": 45.0})]
