"""The device lifecycle shared by every HAL device: transitions, faults, close, options."""

from __future__ import annotations

import threading

import pytest
from memory_devices import MemoryHeater

from cell.hal import Device, DeviceTimeout, DriverOptionError, HalError, LifecycleError, State


class Probe(Device):
    """A device that records its hooks and can be told to fail one."""

    kind = "probe"

    def __init__(self, name: str, *, rate_hz: float = 1.0, fail: str = "") -> None:
        super().__init__(name)
        self.rate_hz = rate_hz
        self.fail = fail
        self.hooks: list[str] = []

    def _hook(self, name):
        self.hooks.append(name)
        if self.fail == name:
            raise DeviceTimeout(f"{name} failed")

    def _on_configure(self):
        self._hook("configure")

    def _on_activate(self):
        self._hook("activate")

    def _on_deactivate(self):
        self._hook("deactivate")

    def _on_recover(self):
        self._hook("recover")

    def _on_shutdown(self):
        self._hook("shutdown")


def test_full_cycle():
    d = Probe("p")
    d.configure()
    d.activate()
    d.deactivate()
    d.close()
    assert d.hooks == ["configure", "activate", "deactivate", "shutdown"]
    assert d.state is State.CLOSED


@pytest.mark.parametrize(
    ("steps", "bad"),
    [
        ((), "activate"),
        (("configure",), "configure"),
        (("configure",), "deactivate"),
        (("configure", "activate"), "activate"),
        ((), "recover"),
    ],  # fmt: skip
)
def test_transitions_out_of_order_are_refused(steps, bad):
    d = Probe("p")
    for s in steps:
        getattr(d, s)()
    with pytest.raises(LifecycleError, match=f"cannot {bad}"):
        getattr(d, bad)()


def test_failed_configure_tears_down_and_can_be_retried():
    d = Probe("p", fail="configure")
    with pytest.raises(DeviceTimeout):
        d.configure()
    assert d.state is State.UNCONFIGURED and d.hooks == ["configure", "shutdown"]
    d.fail = ""
    d.configure()
    assert d.state is State.INACTIVE


def test_failed_activate_is_an_error_state_and_recover_leaves_it():
    d = Probe("p", fail="activate")
    d.configure()
    with pytest.raises(DeviceTimeout):
        d.activate()
    assert d.state is State.ERROR and isinstance(d.fault, DeviceTimeout)
    with pytest.raises(LifecycleError, match="in error .*recover"):
        d.deactivate()
    d.recover()
    assert d.state is State.INACTIVE and d.fault is None


def test_fault_from_another_thread_notifies_once():
    d = Probe("p")
    d.configure()
    d.activate()
    seen = []
    d.add_fault_listener(lambda dev, err: seen.append((dev, err)))
    threads = [threading.Thread(target=d._enter_error, args=(HalError(f"e{i}"),)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert d.state is State.ERROR and len(seen) == 1 and seen[0][0] is d


def test_a_failing_listener_does_not_hide_the_fault_from_others():
    d = Probe("p")
    d.configure()
    seen = []

    def broken(dev, err):
        raise RuntimeError("listener bug")

    d.add_fault_listener(broken)
    d.add_fault_listener(lambda dev, err: seen.append(err))
    d._enter_error(HalError("x"))
    assert len(seen) == 1


def test_close_is_idempotent_from_any_state_and_survives_a_failing_deactivate():
    for steps in [(), ("configure",), ("configure", "activate")]:
        d = Probe("p", fail="deactivate")
        for s in steps:
            getattr(d, s)()
        d.close()
        d.close()
        assert d.state is State.CLOSED and d.hooks.count("shutdown") == 1


def test_closing_an_active_heater_switches_it_off():
    h = MemoryHeater("h")
    with h:
        h.set_setpoint(45.0)
        h.enable()
    assert not h.on


def test_from_options():
    d = Probe.from_options("p", {"rate_hz": 5.0})
    assert d.rate_hz == 5.0
    with pytest.raises(DriverOptionError, match="no option 'rate'.*valid options: fail, rate_hz"):
        Probe.from_options("p", {"rate": 5.0})


class Supervised(Probe):
    """Its activate hook waits for a supervision thread that reports a fault meanwhile."""

    def _on_activate(self):
        t = threading.Thread(target=self._enter_error, args=(DeviceTimeout("lost"),))
        t.start()
        t.join(timeout=1.0)
        self.reported_without_blocking = not t.is_alive()


def test_fault_during_a_transition_neither_deadlocks_nor_is_overwritten():
    d = Supervised("p")
    d.configure()
    with pytest.raises(LifecycleError, match="activate did not complete: lost"):
        d.activate()
    assert d.reported_without_blocking
    assert d.state is State.ERROR and isinstance(d.fault, DeviceTimeout)


class LostWhileConnecting(Probe):
    def _on_configure(self):
        self._enter_error(DeviceTimeout("gone during handshake"))


def test_fault_while_connecting_fails_configure():
    d = LostWhileConnecting("p")
    with pytest.raises(DeviceTimeout, match="gone during handshake"):
        d.configure()
    assert d.state is State.UNCONFIGURED and d.hooks == ["shutdown"]


def test_with_block_releases_a_device_whose_activation_fails():
    d = Probe("p", fail="activate")
    with pytest.raises(DeviceTimeout), d:
        pytest.fail("the body must not run")
    assert d.state is State.CLOSED and d.hooks[-1] == "shutdown"


class LostWhileRecovering(Probe):
    def _on_recover(self):
        self._enter_error(DeviceTimeout("gone again"))


def test_fault_while_recovering_fails_recover():
    d = LostWhileRecovering("p")
    d.configure()
    d._enter_error(HalError("first"))
    with pytest.raises(DeviceTimeout, match="gone again"):
        d.recover()
    assert d.state is State.ERROR and "gone again" in str(d.fault)


class Forwarding(Probe):
    def __init__(self, name: str, **kwargs) -> None:
        super().__init__(name, **kwargs)


def test_context_reaches_only_parameters_named_for_it():
    d = Forwarding.from_options("p", {"rate_hz": 2.0}, T_world_robot="pose", fail="")
    assert d.rate_hz == 2.0  # options pass through **kwargs; the unnamed pose did not
