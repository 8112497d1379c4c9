"""The execution manager on in-memory devices: a whole program, holds, repairs, resume.

The devices are the HAL's reference implementations; a clock advances their time, so each
run is quick and exact. The program is the two-stage plan of ``test_program``.
"""

from __future__ import annotations

import numpy as np
import pytest
from memory_devices import MemoryCamera, MemoryGripper, MemoryHeater, MemoryRobot
from test_program import _bundle

from cell.execution.cell import Cell, CellError
from cell.execution.journal import Journal
from cell.execution.manager import ExecutionManager
from cell.execution.monitor import Monitor
from cell.execution.operator import OperatorCommand, OperatorInput
from cell.execution.packml import PackState
from cell.execution.program import build_program
from cell.hal.clock import Clock


class MemoryClock(Clock):
    def __init__(self, robots):
        self.t, self.robots = 0.0, robots

    def now_s(self):
        return self.t

    def sleep(self, duration_s):
        self.t += duration_s
        for r in self.robots:
            r.advance(duration_s)


class Crash(BaseException):
    """Stands for the process dying: nothing after it runs."""


def _cell():
    robots = {r: MemoryRobot(f"arm_{r}", q0_rad=[0.0] * 7) for r in ("drape", "grasp1", "grasp2")}
    grippers = {r: MemoryGripper(f"grip_{r}") for r in ("grasp1", "grasp2")}
    for g in grippers.values():
        g.object_present = True
    clock = MemoryClock(list(robots.values()))
    return Cell(
        robots,
        grippers,
        MemoryHeater("heater"),
        MemoryCamera("camera"),
        clock,
        {r: np.eye(4) for r in robots},
    )


def _manager(tmp_path, cell=None, script=(), journal=None):
    bundle = _bundle()
    program = build_program(bundle)
    cell = cell or _cell()
    monitor = Monitor(
        program.drape_force_n,
        None,
        np.eye(4),
        np.zeros((2, 2, 3)),
        np.ones((2, 2)),
        0.01,
        tmp_path,
        camera_check=False,
    )
    journal = journal or Journal.open(tmp_path / "journal.jsonl")
    ops = OperatorInput(list(script))
    return ExecutionManager(cell, program, bundle.limits, journal, ops, monitor, tmp_path)


def _attended(m, poll):
    """``m`` with a person answering through ``poll`` (the run waits for them)."""
    m.operator.poll = poll
    m.operator.interactive = True
    return m


def _states(manager):
    return [e["state"] for e in manager.record.events]


def test_an_unattended_run_goes_through_packml_to_complete(tmp_path):
    m = _manager(tmp_path)
    record = m.run()
    assert m.sm.state is PackState.COMPLETE
    assert _states(m) == ["Resetting", "Idle", "Starting", "Execute", "Completing", "Complete"]
    assert record.steps_done == [s.id for s in m.program.steps]
    # Every robot ends where its plan ends, and the roller pressed at the drape force.
    np.testing.assert_allclose(m.cell.robots["drape"].q, 0.0, atol=1e-9)
    assert all(abs(np.mean(v) - 20.0) < 1e-9 for v in m.monitor.forces.values())
    assert not m.cell.heater.is_enabled()


def test_a_hold_brakes_waits_and_unhold_finishes_the_run(tmp_path):
    script = [
        OperatorCommand("hold", at_s=2.5),
        OperatorCommand("start", at_s=3.0),
        OperatorCommand("unhold", at_s=4.0),
    ]
    m = _manager(tmp_path, script=script)
    m.run()
    states = _states(m)
    assert "Held" in states and states[-1] == "Complete"
    i = states.index("Held")
    assert states[i - 1] == "Holding" and states[i + 1 : i + 3] == ["Unholding", "Execute"]
    # Start is not a command Held takes: it was refused, with the reason kept.
    refused = [r for r in m.journal.records if r.get("what") == "refused"]
    assert refused and "Start is not allowed in Held" in refused[0]["reason"]
    assert m.record.max_start_gap_rad <= 0.01


def test_a_grip_that_closes_on_nothing_holds_for_a_person_then_goes_on(tmp_path):
    cell = _cell()
    cell.grippers["grasp1"].object_present = False
    seen = []

    def ops_poll(elapsed):
        # The person puts the ply edge in the fingers once the cell has called for them.
        if m.open_intervention is not None and not seen:
            seen.append(m.open_intervention)
            cell.grippers["grasp1"].object_present = True
            return [OperatorCommand("acknowledge"), OperatorCommand("unhold")]
        return []

    m = _attended(_manager(tmp_path, cell=cell), ops_poll)
    m.run()
    assert m.sm.state is PackState.COMPLETE
    assert seen and seen[0].kind == "slip" and seen[0].role == "grasp1"
    assert seen[0].step == "s01-grasp"


def test_a_run_that_ends_held_with_nobody_to_answer_returns(tmp_path):
    cell = _cell()
    cell.grippers["grasp1"].object_present = False
    m = _manager(tmp_path, cell=cell)
    m.run()
    assert m.sm.state is PackState.HELD
    assert m.open_intervention is not None and m.open_intervention.kind == "slip"


def _crashed_mid_roll(tmp_path, step_index=4):
    """A run killed while the drape robot moves in step ``step_index``: its cell, program
    steps, the cut step's id and the reopened journal."""
    cell = _cell()
    m = _manager(tmp_path, cell=cell)
    target = m.program.steps[step_index].id

    def crash(step, t):
        if step.id == target and m.cell.robots["drape"].motion_status().moving:
            raise Crash

    m.tick_hooks.append(crash)
    with pytest.raises(Crash):
        m.run()
    m.journal.close()
    return cell, m.program.steps, target, Journal.open(tmp_path / "journal.jsonl")


def test_a_crash_midway_resumes_at_the_cut_step_with_no_step_lost_or_twice(tmp_path):
    cell, steps, target, journal = _crashed_mid_roll(tmp_path)
    assert journal.open_step() == target
    resumed = _manager(tmp_path, cell=cell, journal=journal)
    resumed.run()
    assert resumed.sm.state is PackState.COMPLETE
    done = [r["step"] for r in journal.records if r["kind"] == "done"]
    assert done == [s.id for s in steps]
    assert any(r.get("what") == "retraced" for r in journal.records)


def test_a_hold_during_the_way_back_stops_it_there_and_unhold_finishes_it(tmp_path):
    cell, steps, _, journal = _crashed_mid_roll(tmp_path)
    resumed = _manager(tmp_path, cell=cell, journal=journal)
    held_at = []

    def poll(elapsed):
        # Hold as soon as the drape robot is on its way back; unhold once it is held.
        retraced = any(r.get("what") == "retraced" for r in journal.records)
        drape = cell.robots["drape"]
        if not held_at and not retraced and drape.motion_status().moving:
            held_at.append(len(journal.records))
            return [OperatorCommand("hold")]
        if len(held_at) == 1 and resumed.sm.state is PackState.HELD:
            held_at.append(len(journal.records))
            return [OperatorCommand("unhold")]
        return []

    _attended(resumed, poll)
    resumed.run()
    assert resumed.sm.state is PackState.COMPLETE and len(held_at) == 2
    # Held came before the way back was finished: no retrace was journalled until the unhold.
    between = journal.records[held_at[0] : held_at[1]]
    assert not any(r.get("what") == "retraced" for r in between)
    assert any(r.get("what") == "state" and r.get("state") == "Held" for r in between)
    done = [r["step"] for r in journal.records if r["kind"] == "done"]
    assert done == [s.id for s in steps]


def test_robots_not_where_the_plan_puts_them_are_refused():
    cell = _cell()
    T = np.eye(4)
    T[0, 3] = 0.01
    with pytest.raises(CellError, match=r"arm_grasp1.*10\.0 mm"):
        cell.check_placement(np.eye(4), {"drape": np.eye(4), "grasp1": T, "grasp2": np.eye(4)})


def test_unhold_before_acknowledge_and_an_unrepaired_grip_come_back_to_held(tmp_path):
    cell = _cell()
    cell.grippers["grasp1"].object_present = False
    said = []

    def ops_poll(elapsed):
        # The person: Unhold too early; then acknowledge without repairing; then repair.
        iv = m.open_intervention
        if m.sm.state is not PackState.HELD:
            return []
        said.append((iv.id if iv else None, m.sm.state.value))
        if len(said) == 1:
            return [OperatorCommand("unhold")]
        if len(said) == 2:
            return [OperatorCommand("acknowledge"), OperatorCommand("unhold")]
        if iv is not None:
            cell.grippers["grasp1"].object_present = True
            return [OperatorCommand("acknowledge"), OperatorCommand("unhold")]
        return []

    m = _attended(_manager(tmp_path, cell=cell), ops_poll)
    event = m.journal.event

    def bounded(**fields):  # the old manager retried a refused Hold from Unholding for ever
        assert sum(1 for r in m.journal.records if r.get("what") == "refused") < 20
        return event(**fields)

    m.journal.event = bounded
    m.run()
    assert m.sm.state is PackState.COMPLETE
    assert said[:2] == [(1, "Held"), (1, "Held")] and said[2] == (2, "Held")
    refused = [r for r in m.journal.records if r.get("what") == "refused"]
    assert [r["reason"] for r in refused] == ["intervention 1 is not acknowledged"]
    states = _states(m)
    i = states.index("Unholding")
    assert states[i : i + 4] == ["Unholding", "Execute", "Holding", "Held"]
    assert [iv.kind for iv in m.record.interventions] == ["slip", "slip"]


def test_a_fault_finishing_a_braked_leg_calls_for_a_person_instead_of_ending_the_run(tmp_path):
    from cell.hal.errors import MotionError

    cell = _cell()
    robot = cell.robots["grasp1"]
    real_execute = robot.execute
    failed, seen = [], []

    def blocked(traj, *a, **kw):
        # The arm cannot finish the leg it was braked in (it meets something on the way).
        failed.append(traj)
        raise MotionError("robot 'arm_grasp1': motion did not end within 0.63 s; braking")

    def ops_poll(elapsed):
        if m.sm.state is PackState.EXECUTE and not seen and elapsed >= 0.3:
            return [OperatorCommand("hold")]
        if m.sm.state is not PackState.HELD:
            return []
        if not seen:
            seen.append(m._resume)
            robot.execute = blocked
            return [OperatorCommand("unhold")]
        robot.execute = real_execute
        if m.open_intervention is not None:
            seen.append(m.open_intervention)
            return [OperatorCommand("acknowledge"), OperatorCommand("unhold")]
        return []

    m = _attended(_manager(tmp_path, cell=cell), ops_poll)
    m.run()
    # Held in the middle of grasp1's first leg: the unhold finishes it first, and that fails.
    assert seen[0] is not None and seen[0][1].running.get("grasp1") is not None
    assert failed
    iv = seen[1]
    assert iv.kind == "device" and "did not end" in iv.message
    assert m.sm.state is PackState.COMPLETE
