"""The CANopen heater driver against the CiA 404 simulator on a virtual bus: the Heater
contract, PDO mapping, confirmed commands and the device's own refusals."""

from __future__ import annotations

import time

import pytest
from co_helpers import CONSUMER_S, FaultRecorder, wait_for
from heater_contract import HeaterContract

from cell.hal import CommandRejected, DeviceFault, HeaterLimits, State
from drivers.canopen import heater as h_mod
from drivers.canopen.heater import CanOpenHeater
from drivers.canopen.simulator import HeaterSimulator

NODE = 0x10


@pytest.fixture
def sim(channel):
    s = HeaterSimulator(NODE, channel=channel, time_constant_s=0.05).start()
    yield s
    s.stop()


@pytest.fixture
def make_heater(channel, sim):
    made = []

    def make(**kwargs):
        kwargs.setdefault("heartbeat_consumer_s", CONSUMER_S)
        h = CanOpenHeater("heater", interface="virtual", channel=channel, node_id=NODE, **kwargs)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


@pytest.fixture
def heater(make_heater):
    h = make_heater()
    h.configure()
    h.activate()
    return h


class TestCanOpenHeaterContract(HeaterContract):
    settle_time_s = 0.5
    tolerance_c = 0.05


def test_pdo_mapping_is_written_to_the_device_as_documented(heater, sim):
    def mapped(base):
        return [sim.get(base, i) for i in range(1, sim.get(base, 0) + 1)]

    # RPDO1: set-point (INTEGER16) and control (UNSIGNED8); TPDO1: PV, set-point, status.
    assert mapped(0x1600) == [0x20000110, 0x20000208]
    assert mapped(0x1A00) == [0x71300110, 0x20000110, 0x20000308]
    assert sim.get(0x1400, 1) == 0x200 + NODE and sim.get(0x1800, 1) == 0x180 + NODE
    assert sim.get(0x1800, 2) == 254 and sim.get(0x1800, 5) == heater.node.options.producer_time_ms
    assert sim.get(0x1017, 0) == heater.node.options.producer_time_ms


def test_commands_travel_by_rpdo_and_are_confirmed_by_tpdo(heater, sim, monitor):
    t0 = time.time()
    heater.set_setpoint(42.5)
    assert sim.setpoint_c == pytest.approx(42.5)  # applied before set_setpoint returned
    heater.enable()
    assert sim.enabled and heater.is_enabled()
    assert heater.setpoint_c() == pytest.approx(42.5)
    wait_for(lambda: len(monitor.ids_since(t0, {0x200 + NODE})) >= 2, 2.0)
    assert monitor.ids_since(t0, {0x600 + NODE}) == []  # no SDO while commanding


def test_device_refusing_a_value_beyond_its_own_range_is_command_rejected(make_heater, sim):
    # The cell allows more than the device does (its 0x2000:04 says 120 C): the device keeps
    # its set-point and the TPDO shows it, so the driver reports the refusal.
    with make_heater(limits=HeaterLimits(15.0, 200.0)) as h:
        h.set_setpoint(40.0)
        with pytest.raises(CommandRejected, match="did not take set-point 150 C"):
            h.set_setpoint(150.0)
        assert h.state is State.ACTIVE
        assert sim.setpoint_c == pytest.approx(40.0)


def test_over_temperature_emcy_faults_the_driver_with_its_code(heater, sim):
    sim.over_temperature_c = 30.0
    faults = FaultRecorder()
    heater.add_fault_listener(faults)
    heater.set_setpoint(45.0)
    heater.enable()
    assert faults.event.wait(2.0)
    err = faults.errors[0]
    assert isinstance(err, DeviceFault) and "EMCY 0x4210" in str(err)
    assert not sim.enabled  # the device switched itself off
    assert heater.state is State.ERROR


def test_deactivate_and_close_switch_off_and_stop_the_node(make_heater, sim):
    with make_heater() as h:
        h.set_setpoint(45.0)
        h.enable()
    assert not sim.enabled
    assert sim.nmt_log[-2:] == [0x80, 0x02]  # pre-operational, then stopped
    assert sim.nmt_state == 0x04


def test_values_are_scaled_by_the_decimal_digits_entry(make_heater, sim):
    with make_heater() as h:
        assert h._scale == pytest.approx(0.1)
        assert h.temperature_c() == pytest.approx(sim.ambient_c, abs=0.05)


def test_entries_the_driver_needs_are_named_in_the_module():
    names = {(e.index, e.subindex) for e in h_mod.NEEDED}
    assert {(0x7130, 1), (0x2000, 1), (0x2000, 2), (0x2000, 3), (0x1017, 0)} <= names


def test_the_heater_stays_usable_after_a_refused_enable(heater, sim):
    heater.set_setpoint(40.0)  # confirmed: every earlier RPDO has been processed too
    sim.abort_next(0x2000, 2)  # also refuses the RPDO's write of the control byte
    with pytest.raises(CommandRejected, match="output on"):
        heater.enable()
    assert heater.state is State.ACTIVE
    heater.enable()
    wait_for(lambda: sim.enabled, CONSUMER_S)
