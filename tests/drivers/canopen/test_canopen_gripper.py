"""The CANopen gripper driver against the CiA 401 simulator on a virtual bus: the Gripper
contract, PDO mapping, the timed air-jet pulse, a jammed finger and the error behaviour."""

from __future__ import annotations

import time

import pytest
from co_helpers import CONSUMER_S, FaultRecorder, host_ids, wait_for
from gripper_contract import GripperContract

from cell.hal import CommandRejected, DeviceTimeout, GripperLimits, GripState, State
from drivers.canopen.gripper import CanOpenGripper, grip_state
from drivers.canopen.simulator import GripperSimulator

NODE = 0x11


@pytest.fixture
def sim(channel):
    s = GripperSimulator(NODE, channel=channel, finger_travel_s=0.03).start()
    yield s
    s.stop()


@pytest.fixture
def make_gripper(channel, sim):
    made = []

    def make(**kwargs):
        kwargs.setdefault("heartbeat_consumer_s", CONSUMER_S)
        g = CanOpenGripper("gripper", interface="virtual", channel=channel, node_id=NODE,
                           **kwargs)  # fmt: skip
        made.append(g)
        return g

    yield make
    for g in made:
        g.close()


@pytest.fixture
def gripper(make_gripper):
    g = make_gripper()
    g.configure()
    g.activate()
    return g


class TestCanOpenGripperContract(GripperContract):
    @pytest.fixture
    def place_object(self, sim):
        def place(gripper, present):
            sim.object_present = present

        return place

    @pytest.fixture
    def pulses_made(self, sim):
        return lambda gripper: len(sim.air_pulses)


def test_pdo_mapping_and_error_behaviour_are_configured_as_documented(gripper, sim):
    def mapped(base):
        return [sim.get(base, i) for i in range(1, sim.get(base, 0) + 1)]

    assert mapped(0x1600) == [0x62000108, 0x21000110, 0x21000208]
    assert mapped(0x1A00) == [0x60000108, 0x21000308]
    # Fingers keep their state on a communication error; the air-jet valve closes.
    assert sim.get(0x6206, 1) == 0x00
    assert (sim.get(0x6206, 2), sim.get(0x6207, 2)) == (0x01, 0x00)


def test_sensor_bits_decode_to_grip_states():
    assert grip_state(0x01) is GripState.OPEN
    assert grip_state(0x02) is GripState.CLOSED_EMPTY
    assert grip_state(0x04 | 0x08) is GripState.HOLDING  # the air-valve bit is not a finger
    assert grip_state(0x00) is GripState.MOVING
    assert grip_state(0x03) is GripState.UNKNOWN


def test_fingers_report_moving_until_they_arrive(gripper, sim):
    sim.finger_travel_s = 0.2
    gripper.node.send_rpdo((1, 0, gripper._pulse_request))  # start closing without waiting
    wait_for(lambda: gripper.grip_state() is GripState.MOVING, 0.1)
    wait_for(lambda: gripper.grip_state() is not GripState.MOVING, 1.0)
    assert gripper.grip_state() is GripState.CLOSED_EMPTY


def test_air_pulse_is_timed_by_the_device(gripper, sim):
    gripper.air_pulse(0.1)
    assert sim.air_pulses == [pytest.approx(0.1)]
    wait_for(lambda: gripper.node.state()[0] & 0x08, 0.1)  # the valve feedback says open
    with pytest.raises(CommandRejected, match="air valve still open"):
        gripper.air_pulse(0.1)
    wait_for(lambda: not sim.valve_open, 0.5)  # the device closed it by itself
    wait_for(lambda: not gripper.node.state()[0] & 0x08, 0.1)
    gripper.air_pulse(0.05)
    assert sim.air_pulses == [pytest.approx(0.1), pytest.approx(0.05)]


def test_a_pulse_the_device_does_not_acknowledge_is_rejected(make_gripper, sim):
    sim.max_air_pulse_s = 0.2  # the valve driver takes less than the cell's limit
    with make_gripper(limits=GripperLimits(max_air_pulse_s=1.0, motion_timeout_s=1.0)) as g:
        with pytest.raises(CommandRejected, match="did not acknowledge an air pulse of 500 ms"):
            g.air_pulse(0.5)
        assert g.state is State.ACTIVE and sim.air_pulses == []
        g.air_pulse(0.1)
        assert sim.air_pulses == [pytest.approx(0.1)]


def test_a_jammed_finger_is_a_timeout_and_an_error(make_gripper, sim):
    g = make_gripper(limits=GripperLimits(max_air_pulse_s=1.0, motion_timeout_s=0.15))
    g.configure()
    g.activate()
    sim.jammed = True
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="jam"):
        g.close_fingers()
    assert 0.15 <= time.monotonic() - t0 < 0.5
    assert g.state is State.ERROR


def test_closing_the_driver_keeps_the_ply_and_closes_the_air_valve(make_gripper, sim):
    sim.object_present = True
    with make_gripper() as g:
        assert g.close_fingers() is GripState.HOLDING
        g.air_pulse(1.0)
        assert sim.valve_open
    assert sim.nmt_state == 0x04  # STOPPED: CiA 401 error behaviour applied
    assert not sim.valve_open
    assert sim.closing and sim.position >= sim.GRIP_WINDOW


def test_a_silent_gripper_is_reported_and_left_alone(gripper, sim, monitor):
    faults = FaultRecorder()
    gripper.add_fault_listener(faults)
    t0 = time.monotonic()
    sim.silence()
    assert faults.event.wait(3 * CONSUMER_S)
    assert faults.t_monotonic - t0 <= CONSUMER_S * 1.1
    assert isinstance(faults.errors[0], DeviceTimeout)
    time.sleep(CONSUMER_S)
    gripper.close()
    assert monitor.ids_since(faults.t_wall, host_ids(NODE)) == []


def test_recover_does_not_move_the_fingers(gripper, sim):
    sim.object_present = True
    assert gripper.close_fingers() is GripState.HOLDING
    sim.stop_heartbeat()
    wait_for(lambda: gripper.state is State.ERROR, 3 * CONSUMER_S)
    sim.resume()
    gripper.recover()
    assert gripper.grip_state() is GripState.HOLDING and sim.closing
