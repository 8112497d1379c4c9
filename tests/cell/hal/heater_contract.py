"""The Heater contract: every Heater implementation must pass these tests.

Subclass ``HeaterContract`` and provide ``make_heater`` (a factory returning an unconfigured
Heater whose air settles within ``settle_time_s``). A device on an emulator's clock overrides
``let_time_pass`` to step its world instead of sleeping.
"""

from __future__ import annotations

import time

import pytest

from cell.hal import HalError, LifecycleError, LimitViolation, State


class HeaterContract:
    settle_time_s = 0.0
    tolerance_c = 0.05
    time_step_s = 0.01

    @pytest.fixture
    def let_time_pass(self):
        """``let_time_pass(dt)`` advances the device's clock by ``dt`` s (real time here)."""
        return time.sleep

    @pytest.fixture
    def heater(self, make_heater):
        h = make_heater()
        yield h
        h.close()

    @pytest.fixture
    def active(self, heater):
        heater.configure()
        heater.activate()
        return heater

    def test_inactive_refuses_heating_but_reports(self, heater):
        heater.configure()
        with pytest.raises(LifecycleError, match="activate"):
            heater.enable()
        with pytest.raises(LifecycleError):
            heater.set_setpoint(45.0)
        assert not heater.is_enabled()
        assert 0.0 < heater.temperature_c() < 40.0
        heater.enable(False)  # switching off is always allowed

    def test_unconfigured_refuses_reading(self, heater):
        with pytest.raises(LifecycleError, match="configure"):
            heater.temperature_c()

    @pytest.mark.parametrize("setpoint_c", [61.0, 14.0, float("nan"), float("inf")])
    def test_refuses_setpoint_outside_limits(self, active, setpoint_c):
        before = active.setpoint_c()
        with pytest.raises(LimitViolation, match="set-point"):
            active.set_setpoint(setpoint_c)
        assert active.setpoint_c() == pytest.approx(before)

    def test_reaches_its_setpoint(self, active, let_time_pass):
        start, waited = active.temperature_c(), 0.0
        active.set_setpoint(45.0)
        active.enable()
        assert active.is_enabled()
        assert active.setpoint_c() == pytest.approx(45.0)
        while abs(active.temperature_c() - 45.0) > self.tolerance_c:
            assert waited < self.settle_time_s + 5.0, f"stuck at {active.temperature_c()} C"
            let_time_pass(self.time_step_s)
            waited += self.time_step_s
        assert start < 40.0  # it really heated, from ambient

    def test_in_error_refuses_heating(self, active):
        active._enter_error(HalError("injected fault"))
        with pytest.raises(LifecycleError, match="in error"):
            active.enable()
        with pytest.raises(LifecycleError, match="in error"):
            active.set_setpoint(40.0)

    def test_deactivate_switches_the_output_off(self, active):
        active.set_setpoint(45.0)
        active.enable()
        active.deactivate()
        assert active.state is State.INACTIVE
        assert not active.is_enabled()

    def test_close_is_idempotent(self, active):
        active.close()
        active.close()
        assert active.state is State.CLOSED
        with pytest.raises(LifecycleError):
            active.temperature_c()

    def test_self_test_mentions_the_temperature(self, active):
        assert " C" in active.self_test()
