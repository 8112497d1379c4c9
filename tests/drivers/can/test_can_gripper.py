"""The CAN gripper driver against the gripper simulator on a virtual bus: the Gripper contract
plus air-jet, jam and supervision behaviour."""

from __future__ import annotations

import time

import pytest
from can_helpers import HB_S, FaultRecorder, wait_for
from gripper_contract import GripperContract

from cell.hal import CommandRejected, DeviceTimeout, GripperLimits, GripState, State
from drivers.can import protocol as p
from drivers.can.gripper import CanGripper
from drivers.can.simulator import GripperSimulator

NODE = 0x11
HOST_IDS = {p.REQUEST_BASE + NODE, p.HOST_HEARTBEAT_BASE + NODE}


@pytest.fixture
def sim(channel):
    s = GripperSimulator(
        NODE, channel=channel, finger_travel_s=0.03, boot_heartbeat_period_s=0.02
    ).start()
    yield s
    s.stop()


@pytest.fixture
def make_gripper(channel, sim):
    made = []

    def make(**kwargs):
        kwargs.setdefault("heartbeat_period_s", HB_S)
        g = CanGripper("gripper", interface="virtual", channel=channel, node_id=NODE, **kwargs)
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


class TestCanGripperContract(GripperContract):
    @pytest.fixture
    def place_object(self, sim):
        def place(gripper, present):
            sim.object_present = present

        return place

    @pytest.fixture
    def pulses_made(self, sim):
        return lambda gripper: len(sim.air_pulses)


def test_fingers_report_moving_until_they_arrive(gripper, sim):
    sim.finger_travel_s = 0.2
    gripper.node.link.request(p.Op.GRIPPER_CLOSE)  # start without waiting
    assert gripper.grip_state() is GripState.MOVING
    wait_for(lambda: gripper.grip_state() is not GripState.MOVING, 1.0)
    assert gripper.grip_state() is GripState.CLOSED_EMPTY


def test_air_pulse_opens_the_valve_for_its_duration(gripper, sim):
    gripper.air_pulse(0.1)
    assert sim.air_pulses == [pytest.approx(0.1)]
    assert sim.valve_open
    with pytest.raises(CommandRejected, match="BUSY"):
        gripper.air_pulse(0.1)  # the valve is still open
    wait_for(lambda: not sim.valve_open, 0.5)
    gripper.air_pulse(0.05)
    assert len(sim.air_pulses) == 2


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


def test_silent_gripper_reported_within_heartbeat_period(gripper, sim, monitor):
    faults = FaultRecorder()
    gripper.add_fault_listener(faults)
    wait_for(lambda: len(monitor.ids_since(0, HOST_IDS)) > 3, 1.0)
    t0 = time.monotonic()
    sim.silence()
    assert faults.event.wait(2 * HB_S)
    assert faults.t_monotonic - t0 < HB_S
    assert isinstance(faults.errors[0], DeviceTimeout)
    time.sleep(HB_S)
    assert monitor.ids_since(faults.t_wall, HOST_IDS) == []


def test_losing_the_host_closes_the_valve_but_keeps_the_ply(gripper, sim):
    sim.object_present = True
    assert gripper.close_fingers() is GripState.HOLDING
    gripper.air_pulse(1.0)
    sim.stop_heartbeat()
    wait_for(lambda: sim.faults & p.FaultFlag.HOST_LOST, 3 * HB_S)
    assert not sim.valve_open
    assert sim.fingers is p.FingerState.HOLDING


def test_faulted_device_refuses_actuation_until_cleared(gripper, sim):
    sim.raise_fault(p.FaultFlag.MECHANICAL)
    wait_for(lambda: gripper.state is State.ERROR, HB_S)
    assert "MECHANICAL" in str(gripper.fault)
    with pytest.raises(Exception, match="MECHANICAL"):
        gripper.recover()  # a real fault is not cleared by reconnecting
