"""The host side of a CANopen device (``drivers.canopen.node``), through the heater and gripper
drivers against their simulators: NMT start-up, heartbeat watchdog, EMCY, SDO aborts and
timeouts, bus errors, recovery."""

from __future__ import annotations

import time

import pytest
from co_helpers import CONSUMER_S, FaultRecorder, host_ids, wait_for

from cell.hal import (
    BusError,
    CommandRejected,
    DeviceFault,
    DeviceTimeout,
    HalError,
    LifecycleError,
    State,
)
from drivers.canopen.gripper import CanOpenGripper
from drivers.canopen.heater import CanOpenHeater
from drivers.canopen.node import emcy_error
from drivers.canopen.simulator import GripperSimulator, HeaterSimulator

NODE = 0x10


@pytest.fixture
def sim(channel):
    s = HeaterSimulator(NODE, channel=channel, time_constant_s=0.05).start()
    yield s
    s.stop()


@pytest.fixture
def make_heater(channel):
    made = []

    def make(node_id=NODE, **kwargs):
        kwargs.setdefault("heartbeat_consumer_s", CONSUMER_S)
        h = CanOpenHeater("heater", interface="virtual", channel=channel, node_id=node_id,
                          **kwargs)  # fmt: skip
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


@pytest.fixture
def heater(make_heater, sim):
    h = make_heater()
    h.configure()
    h.activate()
    return h


# -- NMT start-up ------------------------------------------------------------------------


def test_start_up_resets_configures_and_starts_the_node(heater, sim):
    # Reset communication (boot-up follows), SDO configuration, then start.
    assert sim.nmt_log == [0x82, 0x01]
    assert sim.nmt_state == 0x05
    assert heater.node.product_code == sim.get(0x1018, 2)
    assert "CiA 404" in heater.self_test()


def test_configure_waits_for_the_boot_up_of_a_device_that_was_already_running(make_heater, sim):
    with make_heater():
        pass
    assert sim.nmt_state == 0x04  # left STOPPED by the first host
    with make_heater() as h:
        assert sim.nmt_state == 0x05 and h.state is State.ACTIVE


def test_a_device_that_never_boots_is_a_timeout(channel, make_heater):
    with HeaterSimulator(NODE, channel=channel, boots=False):
        h = make_heater(connect_timeout_s=0.1)
        with pytest.raises(DeviceTimeout, match="sent no boot-up within 0.1 s"):
            h.configure()
        assert h.state is State.UNCONFIGURED


def test_no_device_at_the_node_id_is_a_timeout(make_heater, sim):
    h = make_heater(node_id=0x2A, connect_timeout_s=0.1)
    with pytest.raises(DeviceTimeout, match="node 0x2a .* no boot-up"):
        h.configure()


def test_a_device_of_another_profile_at_the_node_id_is_refused(channel, make_heater):
    with GripperSimulator(0x21, channel=channel):
        h = make_heater(node_id=0x21)
        with pytest.raises(HalError, match="is a CiA 401 device .* not CiA 404; check the node_id"):
            h.configure()
        assert h.state is State.UNCONFIGURED


def test_a_device_that_leaves_operational_is_a_fault(heater, sim):
    sim._on_nmt(0, bytearray([0x80, NODE]), 0.0)  # someone else puts it in PRE-OPERATIONAL
    wait_for(lambda: heater.state is State.ERROR, CONSUMER_S)
    assert isinstance(heater.fault, DeviceFault) and "left OPERATIONAL" in str(heater.fault)


# -- SDO -----------------------------------------------------------------------------------


def test_sdo_abort_during_start_up_names_the_object_and_the_abort_code(make_heater, sim):
    sim.abort_next(0x1017, 0, code=0x06090030)
    h = make_heater()
    with pytest.raises(CommandRejected, match=r"0x1017:00 .*SDO abort 0x06090030") as info:
        h.configure()
    assert "Value range of parameter exceeded" in str(info.value)
    assert h.state is State.UNCONFIGURED
    h.configure()  # the abort was a one-off: retrying works
    assert h.state is State.INACTIVE


def test_sdo_abort_of_a_pdo_mapping_is_refused(make_heater, sim):
    sim.abort_next(0x1A00, 1)
    with pytest.raises(CommandRejected, match="TxPDO1.*SDO abort 0x08000020"):
        make_heater().configure()


def test_sdo_abort_at_run_time_leaves_the_device_usable(heater, sim):
    sim.abort_next(0x1001, 0, code=0x06020000)
    with pytest.raises(CommandRejected, match="0x1001:00 .*SDO abort 0x06020000"):
        heater.self_test()
    assert heater.state is State.ACTIVE
    assert "error register 0x00" in heater.self_test()


def test_a_late_sdo_answer_is_a_timeout_and_a_fault(heater, sim):
    sim.sdo_delay_s = 0.2  # longer than the 0.1 s response timeout
    with pytest.raises(DeviceTimeout, match="no SDO answer"):
        heater.self_test()
    assert heater.state is State.ERROR
    sim.sdo_delay_s = 0.0
    heater.recover()
    assert heater.state is State.INACTIVE


# -- heartbeat -----------------------------------------------------------------------------


@pytest.mark.parametrize("fault", ["silence", "stop_heartbeat"])
def test_heartbeat_loss_is_reported_within_the_consumer_time_and_nothing_more_is_sent(
    heater, sim, monitor, fault
):
    faults = FaultRecorder()
    heater.add_fault_listener(faults)
    heater.set_setpoint(40.0)
    wait_for(lambda: heater.node._last_heartbeat is not None, CONSUMER_S)
    t0 = time.monotonic()
    getattr(sim, fault)()
    assert faults.event.wait(3 * CONSUMER_S)
    latency = faults.t_monotonic - t0
    # The loss is declared within the consumer time of the last heartbeat heard (so within it
    # of the moment the device fell silent); the 10 % margin is for a loaded machine's threads.
    assert CONSUMER_S * 0.9 <= heater.node.last_loss_age_s <= CONSUMER_S * 1.1
    assert latency <= CONSUMER_S * 1.1, f"loss reported after {latency:.3f} s"
    assert isinstance(faults.errors[0], DeviceTimeout) and "consumer time" in str(faults.errors[0])
    with pytest.raises(LifecycleError, match="in error"):
        heater.set_setpoint(41.0)
    time.sleep(CONSUMER_S)
    heater.close()  # closing a lost device does not try to talk to it either
    assert monitor.ids_since(faults.t_wall, host_ids(NODE)) == []
    assert len(faults.errors) == 1


def test_a_quiet_but_healthy_device_stays_active(heater):
    time.sleep(3 * CONSUMER_S)  # no commands at all: supervision alone must not trip
    assert heater.state is State.ACTIVE and heater.fault is None


def test_recover_after_the_device_returns_and_not_before(heater, sim):
    heater.set_setpoint(45.0)
    heater.enable()
    sim.silence()
    wait_for(lambda: heater.state is State.ERROR, 3 * CONSUMER_S)
    with pytest.raises(DeviceTimeout, match="no boot-up"):
        heater.recover()
    assert heater.state is State.ERROR
    sim.resume()
    heater.recover()
    assert heater.state is State.INACTIVE
    assert not heater.is_enabled() and not sim.enabled  # recovering never leaves it on
    heater.activate()
    heater.set_setpoint(30.0)
    assert sim.setpoint_c == pytest.approx(30.0)


# -- EMCY ----------------------------------------------------------------------------------


def test_emcy_is_reported_within_50_ms_with_its_code(heater, sim):
    faults = FaultRecorder()
    heater.add_fault_listener(faults)
    t0 = time.monotonic()
    sim.send_emcy(0x5000, register=0x01)
    assert faults.event.wait(1.0)
    latency = faults.t_monotonic - t0
    assert latency < 0.05, f"EMCY reported after {latency * 1000:.1f} ms"
    assert isinstance(faults.errors[0], DeviceFault)
    assert "EMCY 0x5000 (Device Hardware)" in str(faults.errors[0])
    assert heater.state is State.ERROR


def test_a_persisting_emcy_is_not_cleared_by_reconnecting(heater, sim):
    sim.send_emcy(0x4210, register=0x09)
    wait_for(lambda: heater.state is State.ERROR, 1.0)
    with pytest.raises(DeviceFault, match="error register 0x09"):
        heater.recover()
    sim.clear_fault()
    heater.recover()
    assert heater.state is State.INACTIVE


@pytest.mark.parametrize(
    ("code", "cls", "desc"),
    [
        (0x4210, DeviceFault, "Temperature"),
        (0x8130, BusError, "Monitoring"),
        (0x8120, BusError, "Monitoring"),
        (0x3100, DeviceFault, "Voltage"),
        (0xFF01, DeviceFault, "Device Specific"),
    ],
)
def test_emcy_classes_map_to_hal_errors(code, cls, desc):
    err = emcy_error("dev", 5, code, 0x11, desc)
    assert type(err) is cls
    assert f"EMCY 0x{code:04X} ({desc}), error register 0x11" in str(err)


def test_emcy_error_reset_is_not_a_fault(heater, sim):
    sim.clear_fault()
    time.sleep(0.05)
    assert heater.state is State.ACTIVE


# -- bus errors ----------------------------------------------------------------------------


def test_bus_off_is_a_bus_error(heater, sim):
    sim.send_error_frame(bus_off=True)
    wait_for(lambda: heater.state is State.ERROR, CONSUMER_S)
    assert isinstance(heater.fault, BusError) and "bus-off" in str(heater.fault)


def test_an_occasional_error_frame_is_tolerated_a_burst_is_not(heater, sim):
    sim.send_error_frame()
    time.sleep(0.05)
    assert heater.state is State.ACTIVE
    for _ in range(25):
        sim.send_error_frame()
    wait_for(lambda: heater.state is State.ERROR, CONSUMER_S)
    assert isinstance(heater.fault, BusError)


def test_a_failing_bus_is_a_bus_error_and_recover_opens_a_new_connection(heater, sim):
    heater.node.network.bus.shutdown()  # the adapter goes away under the driver
    with pytest.raises(HalError):
        heater.set_setpoint(40.0)
    wait_for(lambda: heater.state is State.ERROR, CONSUMER_S)
    assert isinstance(heater.fault, BusError)
    heater.recover()
    heater.activate()
    heater.set_setpoint(40.0)
    assert sim.setpoint_c == pytest.approx(40.0)


# -- simulate option -------------------------------------------------------------------------


@pytest.mark.parametrize("driver", [CanOpenHeater, CanOpenGripper])
def test_simulate_option_runs_an_in_process_device(channel, driver):
    with driver("dev", interface="virtual", channel=channel, node_id=0x30,
                heartbeat_consumer_s=CONSUMER_S, simulate=True) as d:  # fmt: skip
        assert "simulated" in d.self_test()
        assert d.node.simulator.node_id == 0x30
    assert d.node.simulator is None
