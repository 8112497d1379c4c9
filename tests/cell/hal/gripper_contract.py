"""The Gripper contract: every Gripper implementation must pass these tests.

Subclass ``GripperContract`` and provide ``make_gripper`` (a factory returning an unconfigured
Gripper), ``place_object`` (a callable ``place_object(gripper, present: bool)`` that puts a
ply between the fingers or takes it away) and ``pulses_made`` (a callable
``pulses_made(gripper) -> int``: how many air pulses the device side has made, read from the
device or its simulator, never from the driver).
"""

from __future__ import annotations

import pytest

from cell.hal import GripperLimits, GripState, HalError, LifecycleError, LimitViolation, State


class GripperContract:
    @pytest.fixture
    def gripper(self, make_gripper):
        g = make_gripper()
        yield g
        g.close()

    @pytest.fixture
    def active(self, gripper):
        gripper.configure()
        gripper.activate()
        return gripper

    def test_inactive_refuses_fingers_and_air(self, gripper):
        gripper.configure()
        with pytest.raises(LifecycleError, match="activate"):
            gripper.close_fingers()
        with pytest.raises(LifecycleError):
            gripper.open_fingers()
        with pytest.raises(LifecycleError):
            gripper.air_pulse(0.1)
        assert gripper.grip_state() is GripState.OPEN

    def test_unconfigured_refuses_reading(self, gripper):
        with pytest.raises(LifecycleError, match="configure"):
            gripper.grip_state()

    def test_close_on_nothing_then_open(self, active, place_object):
        place_object(active, False)
        assert active.close_fingers() is GripState.CLOSED_EMPTY
        assert active.grip_state() is GripState.CLOSED_EMPTY
        assert active.open_fingers() is GripState.OPEN
        assert active.grip_state() is GripState.OPEN

    def test_close_on_a_ply_holds_it(self, active, place_object):
        place_object(active, True)
        assert active.close_fingers() is GripState.HOLDING
        assert active.grip_state() is GripState.HOLDING

    @pytest.mark.parametrize("duration_s", [0.0, -0.1, float("nan"), 1.5])
    def test_refuses_air_pulse_outside_limits(self, active, duration_s):
        with pytest.raises(LimitViolation, match="air pulse"):
            active.air_pulse(duration_s)

    def test_air_pulse_within_limits_reaches_the_valve(self, active, pulses_made):
        before = pulses_made(active)
        active.air_pulse(0.05)
        assert pulses_made(active) == before + 1

    def test_a_refused_air_pulse_never_reaches_the_valve(self, active, pulses_made):
        before = pulses_made(active)
        with pytest.raises(LimitViolation):
            active.air_pulse(10.0)
        assert pulses_made(active) == before

    def test_deactivate_keeps_the_ply(self, active, place_object):
        place_object(active, True)
        active.close_fingers()
        active.deactivate()
        assert active.state is State.INACTIVE
        assert active.grip_state() is GripState.HOLDING

    def test_in_error_refuses_fingers_and_air(self, active):
        active._enter_error(HalError("injected fault"))
        with pytest.raises(LifecycleError, match="in error"):
            active.open_fingers()
        with pytest.raises(LifecycleError, match="in error"):
            active.air_pulse(0.05)

    def test_close_is_idempotent(self, active):
        active.close()
        active.close()
        assert active.state is State.CLOSED
        with pytest.raises(LifecycleError):
            active.grip_state()

    def test_limits_default_is_sane(self, gripper):
        assert isinstance(gripper.limits, GripperLimits)
        assert gripper.limits.max_air_pulse_s >= 0.05
