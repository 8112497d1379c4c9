"""The CAN heater driver against the heater simulator on a virtual bus: the Heater contract
plus supervision, acknowledgement, timeout and bus-error behaviour."""

from __future__ import annotations

import math
import time

import pytest
from can_helpers import HB_S, FaultRecorder, wait_for
from heater_contract import HeaterContract

from cell.hal import (
    BusError,
    CommandRejected,
    DeviceFault,
    DeviceTimeout,
    HalError,
    HeaterLimits,
    LifecycleError,
    State,
)
from drivers.can import protocol as p
from drivers.can.heater import CanHeater
from drivers.can.simulator import GripperSimulator, HeaterSimulator

NODE = 0x10
HOST_IDS = {p.REQUEST_BASE + NODE, p.HOST_HEARTBEAT_BASE + NODE}


@pytest.fixture
def sim(channel):
    s = HeaterSimulator(
        NODE, channel=channel, time_constant_s=0.05, boot_heartbeat_period_s=0.02
    ).start()
    yield s
    s.stop()


@pytest.fixture
def make_heater(channel, sim):
    made = []

    def make(**kwargs):
        kwargs.setdefault("heartbeat_period_s", HB_S)
        h = CanHeater("heater", interface="virtual", channel=channel, node_id=NODE, **kwargs)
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


class TestCanHeaterContract(HeaterContract):
    settle_time_s = 0.5
    tolerance_c = 0.05


# -- supervision ---------------------------------------------------------------------------


def test_silent_device_reported_within_heartbeat_period_and_nothing_more_sent(heater, sim, monitor):
    faults = FaultRecorder()
    heater.add_fault_listener(faults)
    wait_for(lambda: len(monitor.ids_since(0, HOST_IDS)) > 3, 1.0)  # supervision is running
    t0 = time.monotonic()
    sim.silence()
    assert faults.event.wait(2 * HB_S)
    latency = faults.t_monotonic - t0
    assert latency < HB_S, f"loss reported after {latency:.3f} s"
    assert isinstance(faults.errors[0], DeviceTimeout)
    assert heater.state is State.ERROR
    time.sleep(2 * HB_S)
    with pytest.raises(LifecycleError, match="in error"):
        heater.temperature_c()
    with pytest.raises(LifecycleError):
        heater.set_setpoint(40.0)
    assert monitor.ids_since(faults.t_wall, HOST_IDS) == []
    assert len(faults.errors) == 1


def test_lost_heartbeat_alone_is_detected(heater, sim, monitor):
    faults = FaultRecorder()
    heater.add_fault_listener(faults)
    t0 = time.monotonic()
    sim.stop_heartbeat()  # still answering requests
    assert faults.event.wait(2 * HB_S)
    assert faults.t_monotonic - t0 < HB_S
    time.sleep(HB_S)
    assert monitor.ids_since(faults.t_wall, HOST_IDS) == []


def test_unanswered_request_is_a_device_timeout(heater, sim):
    sim.silence()
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        heater.set_setpoint(40.0)
    assert time.monotonic() - t0 < HB_S
    assert heater.state is State.ERROR


def test_a_late_acknowledgement_is_a_timeout_and_never_answers_a_later_request(heater, sim):
    sim.response_delay_s = 0.15  # longer than the 0.1 s acknowledgement timeout
    with pytest.raises(DeviceTimeout, match="no answer to HEATER_SETPOINT"):
        heater.set_setpoint(40.0)
    assert heater.state is State.ERROR
    sim.response_delay_s = 0.0
    heater.recover()  # the late ACK arrives around this handshake and must be ignored
    time.sleep(0.1)
    heater.activate()
    # The write was applied although its ACK came late: after a timeout, read back.
    assert heater.setpoint_c() == pytest.approx(40.0)
    assert heater.temperature_c() < 40.0


def test_heartbeats_keep_a_quiet_but_healthy_device_alive(heater):
    time.sleep(3 * HB_S)  # no requests at all: supervision alone must not trip
    assert heater.state is State.ACTIVE
    assert heater.fault is None


def test_device_goes_safe_when_the_host_stops_supervising(heater, sim):
    heater.set_setpoint(45.0)
    heater.enable()
    assert sim.enabled
    sim.stop_heartbeat()  # host declares the device lost and stops its own heartbeat...
    wait_for(lambda: heater.state is State.ERROR, 2 * HB_S)
    # ...so the device's guard trips and it switches its output off by itself.
    wait_for(lambda: not sim.enabled, 2 * HB_S)
    assert sim.faults & p.FaultFlag.HOST_LOST


def test_recover_after_the_device_returns(heater, sim):
    heater.set_setpoint(45.0)
    heater.enable()
    sim.silence()
    wait_for(lambda: heater.state is State.ERROR, 2 * HB_S)
    sim.resume()
    heater.recover()
    assert heater.state is State.INACTIVE
    assert not heater.is_enabled()  # recovering never leaves the output on
    assert sim.faults == p.FaultFlag.NONE
    heater.activate()
    heater.set_setpoint(30.0)
    assert heater.setpoint_c() == pytest.approx(30.0)


def test_recover_fails_while_the_device_is_still_silent(heater, sim):
    sim.silence()
    wait_for(lambda: heater.state is State.ERROR, 2 * HB_S)
    with pytest.raises(DeviceTimeout):
        heater.recover()
    assert heater.state is State.ERROR


# -- acknowledgement -----------------------------------------------------------------------


def test_nack_raises_and_the_device_stays_usable(heater, sim):
    sim.nack_next(1, p.Status.BUSY)
    with pytest.raises(CommandRejected, match="BUSY"):
        heater.set_setpoint(40.0)
    assert heater.state is State.ACTIVE
    heater.set_setpoint(40.0)
    assert sim.setpoint_c == pytest.approx(40.0)


def test_device_refuses_a_value_beyond_its_own_range(make_heater, sim):
    # The cell allows more than the device does: the device's NACK is the last line.
    with make_heater(limits=HeaterLimits(15.0, 200.0)) as h:
        with pytest.raises(CommandRejected, match="BAD_VALUE"):
            h.set_setpoint(150.0)
        assert sim.setpoint_c < 150.0


def test_every_write_is_acknowledged_on_the_bus(heater, monitor):
    heater.set_setpoint(42.0)
    heater.enable()

    def frames(base):
        return [m for m in list(monitor.frames) if m.arbitration_id == base + NODE]

    # The recorder runs in its own thread: let it catch up with both writes and their answers
    # (on a loaded machine it can lag the driver by more than a heartbeat period).
    wait_for(
        lambda: len(frames(p.REQUEST_BASE)) >= 2
        and len(frames(p.RESPONSE_BASE)) >= len(frames(p.REQUEST_BASE)),
        5.0,
    )
    reqs, resps = frames(p.REQUEST_BASE), frames(p.RESPONSE_BASE)
    acked = {(r.data[0], r.data[1]) for r in resps if r.data[2] == p.Status.ACK}
    assert reqs and all((r.data[0], r.data[1]) in acked for r in reqs)


# -- bus errors ----------------------------------------------------------------------------


def test_bus_off_is_a_bus_error(heater, sim):
    faults = FaultRecorder()
    heater.add_fault_listener(faults)
    sim.send_error_frame(bus_off=True)
    assert faults.event.wait(HB_S)
    assert isinstance(faults.errors[0], BusError)
    assert heater.state is State.ERROR


def test_an_occasional_error_frame_is_tolerated_a_burst_is_not(heater, sim):
    sim.send_error_frame()
    time.sleep(0.05)
    assert heater.state is State.ACTIVE
    for _ in range(25):
        sim.send_error_frame()
    wait_for(lambda: heater.state is State.ERROR, HB_S)
    assert isinstance(heater.fault, BusError)


def test_a_failing_bus_is_a_bus_error(heater):
    heater.node.link._bus.shutdown()  # the adapter goes away under the driver
    with pytest.raises(HalError):
        heater.set_setpoint(40.0)
    wait_for(lambda: heater.state is State.ERROR, HB_S)
    assert isinstance(heater.fault, BusError)


# -- connecting ----------------------------------------------------------------------------


def test_no_device_at_the_node_is_a_timeout(channel, sim):
    h = CanHeater("heater", interface="virtual", channel=channel, node_id=0x2A,
                  heartbeat_period_s=HB_S, connect_timeout_s=0.1)  # fmt: skip
    with pytest.raises(DeviceTimeout, match="no heartbeat from node 0x2a"):
        h.configure()
    assert h.state is State.UNCONFIGURED
    h.close()


def test_wrong_device_type_at_the_node(channel):
    with GripperSimulator(0x21, channel=channel, boot_heartbeat_period_s=0.02):
        h = CanHeater("heater", interface="virtual", channel=channel, node_id=0x21,
                      heartbeat_period_s=HB_S)  # fmt: skip
        with pytest.raises(HalError, match="not a heater"):
            h.configure()
        h.close()


def test_close_releases_the_device_without_tripping_its_guard(make_heater, sim):
    h = make_heater()
    with h:
        h.set_setpoint(45.0)
        h.enable()
    assert h.state is State.CLOSED
    time.sleep(2 * HB_S)
    assert not sim.enabled
    assert sim.faults == p.FaultFlag.NONE


def test_simulate_option_runs_an_in_process_device(channel):
    with CanHeater("heater", interface="virtual", channel=channel, node_id=0x30,
                   heartbeat_period_s=HB_S, simulate=True) as h:  # fmt: skip
        assert "simulated" in h.self_test()
        sim = h.node.simulator
        assert sim is not None and sim.node_id == 0x30
    assert h.node.simulator is None


# -- the device model ----------------------------------------------------------------------


def test_thermal_response_is_first_order(make_heater, sim):
    sim.time_constant_s = 0.3
    with make_heater() as h:
        start = h.temperature_c()
        h.set_setpoint(45.0)
        t0 = time.monotonic()
        h.enable()
        time.sleep(0.3)
        reached = (h.temperature_c() - start) / (45.0 - start)
        elapsed = time.monotonic() - t0
    # After one time constant a first-order system has covered 1 - 1/e = 63 % of the step.
    expected = 1 - math.exp(-elapsed / 0.3)
    assert reached == pytest.approx(expected, abs=0.05)


def test_recover_clears_a_lost_host_despite_fault_heartbeats_during_the_handshake(heater, sim):
    sim.stop_heartbeat()
    wait_for(lambda: sim.faults & p.FaultFlag.HOST_LOST, 3 * HB_S)
    sim.heartbeat_period_s = 0.002  # FAULT heartbeats arrive between the handshake's frames
    sim.resume()
    heater.recover()
    assert heater.state is State.INACTIVE
    assert sim.faults == p.FaultFlag.NONE
    time.sleep(HB_S)
    heater.activate()  # the link is alive: no fault was swallowed during the handshake
    heater.set_setpoint(30.0)
    assert sim.setpoint_c == pytest.approx(30.0)


def test_over_temperature_trips_the_device_and_faults_the_driver(heater, sim):
    sim.over_temperature_c = 30.0
    faults = FaultRecorder()
    heater.add_fault_listener(faults)
    heater.set_setpoint(45.0)
    heater.enable()
    assert faults.event.wait(2.0)
    assert isinstance(faults.errors[0], DeviceFault) and "OVER_TEMPERATURE" in str(faults.errors[0])
    assert not sim.enabled  # the device switched itself off
    assert heater.state is State.ERROR


def test_a_device_fault_present_at_connection_refuses_configure(make_heater, sim):
    sim.raise_fault(p.FaultFlag.SENSOR)
    h = make_heater()
    with pytest.raises(DeviceFault, match="SENSOR"):
        h.configure()
    assert h.state is State.UNCONFIGURED


def test_concurrent_callers_each_get_their_own_answer(make_heater, sim):
    from concurrent.futures import ThreadPoolExecutor

    # Four threads share one link with the simulator's: on a loaded machine a round trip took
    # longer than the default 0.1 s (3 of 4 full-suite runs failed). This test is about whose
    # answer each caller gets, not how fast: the timeout is 2 s here (and the supervision
    # period, which must be longer, 3 s).
    heater = make_heater(response_timeout_s=2.0, heartbeat_period_s=3.0)
    heater.configure()
    heater.activate()
    heater.set_setpoint(33.0)

    def reads(_):
        return [heater.setpoint_c() for _ in range(15)]

    with ThreadPoolExecutor(4) as pool:
        results = [v for batch in pool.map(reads, range(4)) for v in batch]
    assert results == [pytest.approx(33.0)] * 60
    assert heater.state is State.ACTIVE
