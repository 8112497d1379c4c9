"""The execution manager: runs a plan's steps on the cell through the HAL, as a PackML unit.

Each PackML state has one handler that does that state's work and then reports it complete or
waits for a command; the loop only dispatches on the state. Execute runs the program's steps
in order, each journalled (intent before, done after, every motion start in between), so that
a run cut anywhere (a hold, an abort, a killed process) resumes at the first step not done: the
robots first go back along the way they came in the cut step, then the step runs again whole.

It talks to devices only through ``cell.hal``; of the ply it knows only what the roller's
wrench, the grippers and the camera tell the monitor.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cell.execution.cell import Cell
from cell.execution.journal import Journal
from cell.execution.monitor import Defect, Monitor
from cell.execution.motions import join_leg, retrace
from cell.execution.operator import OperatorCommand, OperatorInput
from cell.execution.packml import Command, CommandRefused, PackState, StateMachine
from cell.execution.program import (
    COMPLY,
    POSITION,
    PRESS,
    GripperCommand,
    ModeChange,
    Motion,
    Program,
    Step,
)
from cell.hal import GripState, HalError, ImpedanceCommand, JointTrajectory, Robot
from plans.motion.limits import MotionLimits
from plans.motion.schedule import ROBOTS

log = logging.getLogger(__name__)

#: Control period of the manager, s of device time.
TICK_S = 0.01
#: A motion whose start is within this of the arm's position starts directly; further off, a
#: short leg joins them first (the HAL refuses starts beyond 0.01 rad), rad.
JOIN_TOLERANCE_RAD = 0.002
#: Heater: close enough to its set-point to drape, deg C; longest warm-up before it is called
#: a fault, s.
HEATER_BAND_C = 2.0
HEATER_TIMEOUT_S = 300.0
#: Compliance of a grasping robot holding the ply while the roller works, N/m per axis.
GRASP_COMPLIANCE_N_M = 1500.0
#: How often the grippers' grip is checked while they hold, s.
GRIP_CHECK_S = 0.1
#: The force loop around the roller's impedance: every period, the feed-forward contact force
#: moves by this share of the mean force error, within this share of the set-point. The
#: impedance alone undershoots by the spring's pull on the contact's own compliance.
FORCE_LOOP_PERIOD_S = 0.05
FORCE_LOOP_GAIN = 0.5
FORCE_LOOP_RANGE = 0.3
#: Automatic repairs of a stroke's force defect (rolling it again) before it needs a person.
MAX_REPAIRS = 1
#: Interventions on one step before the cell gives up on it and aborts: a person could not
#: make it go on.
MAX_INTERVENTIONS_PER_STEP = 3


class Interrupt(Exception):  # noqa: N818 - control flow, not an error
    """A step stopped before its end: by a command, or for a defect the cell holds on."""

    def __init__(self, command: Command, reason: str, defect: Defect | None = None) -> None:
        super().__init__(reason)
        self.command, self.reason, self.defect = command, reason, defect
        self.progress: _Progress | None = None


@dataclass
class _Progress:
    """Where each robot is in a step: what is left to do and what was moving."""

    queues: dict
    running: dict
    counters: dict
    t_start: float
    step_t0_s: float


@dataclass
class Intervention:
    """A call for a person: the cell holds until it is acknowledged."""

    id: int
    stage: int
    step: str
    kind: str
    message: str
    evidence: str | None
    t_s: float
    role: str | None = None
    acknowledged_s: float | None = None
    shifts: list = field(default_factory=list)

    def to_json(self) -> dict:
        """The intervention as plain JSON values."""
        return dict(vars(self))


@dataclass
class RunRecord:
    """What the run did, for its report and ``--json``."""

    steps_done: list[str] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    interventions: list[Intervention] = field(default_factory=list)
    max_start_gap_rad: float = 0.0
    repairs: int = 0
    started_s: float | None = None
    ended_s: float | None = None


class ExecutionManager:
    """Runs a program on a cell.

    Args:
        cell: The cell (devices by role, clock).
        program: The steps (``cell.execution.program.build_program``).
        limits: The motion limits the plan was made with (joins and retraces keep them).
        journal: The run's journal (a resumed run passes the existing one).
        operator: Where commands come from.
        monitor: The defect monitor.
        evidence_dir: Where intervention pictures go.
    """

    def __init__(
        self,
        cell: Cell,
        program: Program,
        limits: MotionLimits,
        journal: Journal,
        operator: OperatorInput,
        monitor: Monitor,
        evidence_dir: Path,
    ) -> None:
        self.cell, self.program, self.limits = cell, program, limits
        self.journal, self.operator, self.monitor = journal, operator, monitor
        self.evidence_dir = Path(evidence_dir)
        self.sm = StateMachine()
        self.sm.add_listener(self._on_transition)
        self.record = RunRecord()
        self._mode: dict[str, str | None] = {}
        # Whether each gripper should hold the ply now (closed on it by the program).
        self._holding: dict[str, bool] = {}
        self._t0_clock = cell.clock.now_s()
        #: Called with ``(step, device time)`` before each step runs and at each control tick
        #: inside it (the emulator's fault wiring uses them; execution does not).
        self.step_hooks: list = []
        self.tick_hooks: list = []
        self._open: Intervention | None = None
        self._repairs: dict[str, int] = {}
        self._handlers = {
            PackState.STOPPED: self._stopped,
            PackState.RESETTING: self._resetting,
            PackState.IDLE: self._idle,
            PackState.STARTING: self._starting,
            PackState.EXECUTE: self._execute,
            PackState.COMPLETING: self._completing,
            PackState.HOLDING: self._braking_state,
            PackState.HELD: self._held,
            PackState.UNHOLDING: self._unholding,
            PackState.SUSPENDING: self._braking_state,
            PackState.SUSPENDED: self._suspended,
            PackState.UNSUSPENDING: self._unsuspending,
            PackState.STOPPING: self._braking_state,
            PackState.ABORTING: self._aborting,
            PackState.ABORTED: self._aborted,
            PackState.CLEARING: self._clearing,
        }
        self._auto = deque([Command.RESET, Command.START])
        self._ff_n = program.drape_force_n
        self._ff_samples: list[float] = []
        self._ff_next = 0.0
        # A grasp step held for a person goes on where it stopped once they are done.
        self._resume: tuple[str, _Progress] | None = None
        self._returning = False

    # -- the loop ------------------------------------------------------------------------

    def run(self) -> RunRecord:
        """Run until Complete, or until a wait state with nothing more to hear."""
        while self.sm.state is not PackState.COMPLETE and not self._returning:
            self._handlers[self.sm.state]()
        return self.record

    def elapsed_s(self) -> float:
        """Device time since this manager started, s."""
        return self.cell.clock.now_s() - self._t0_clock

    def _on_transition(self, old: PackState, new: PackState, cause: str) -> None:
        ev = {"t_s": round(self.elapsed_s(), 4), "state": new.value, "from": old.value,
              "cause": cause}  # fmt: skip
        self.record.events.append(ev)
        self.journal.event(what="state", **ev)
        log.info("%s -> %s (%s)", old.value, new.value, cause)

    def _commands(self) -> list[OperatorCommand]:
        return self.operator.poll(self.elapsed_s())

    def _apply(self, cmd: OperatorCommand) -> None:
        """Apply an operator command in a wait state (or refuse it, with the reason logged)."""
        if cmd.name == "acknowledge":
            if self._open is not None:
                self._open.acknowledged_s = self.elapsed_s()
                self.journal.event(what="acknowledged", intervention=self._open.id)
                self._open = None
            return
        if cmd.name == "shift":
            self._shift(cmd.args)
            return
        if cmd.name == "heater":
            self.cell.heater.set_setpoint(float(cmd.args["setpoint_c"]))
            return
        if cmd.name == "unhold" and self._open is not None:
            # Refused here, in Held: Unholding has no Hold of its own to come back with.
            reason = f"intervention {self._open.id} is not acknowledged"
            self.journal.event(what="refused", command="unhold", reason=reason)
            log.warning("Unhold refused: %s", reason)
            return
        try:
            self.sm.command(Command.parse(cmd.name), "operator")
        except CommandRefused as exc:
            self.journal.event(what="refused", command=cmd.name, reason=str(exc))
            log.warning("%s", exc)

    def _shift(self, args: dict) -> None:
        if self._open is None:
            self.journal.event(what="refused", command="shift",
                               reason="no intervention is open")  # fmt: skip
            return
        self._open.shifts.append(dict(args))
        self.journal.event(what="shift", intervention=self._open.id, **args)

    def _wait_for_operator(self) -> None:
        """In a wait state: apply commands as they come; return when the state changed."""
        state = self.sm.state
        while self.sm.state is state:
            cmds = self._commands()
            for c in cmds:
                self._apply(c)
            if self.sm.state is not state:
                return
            if not cmds and self.operator.exhausted:
                self._returning = True
                return
            self.cell.clock.sleep(TICK_S * 10)

    # -- state handlers --------------------------------------------------------------------

    def _stopped(self) -> None:
        if self._auto:
            self.sm.command(self._auto.popleft(), "unattended run")
            return
        self._wait_for_operator()

    def _resetting(self) -> None:
        self.cell.bring_up()
        for role in ROBOTS:
            self._mode[role] = None
        self.sm.complete("devices active", expected=PackState.RESETTING)

    def _idle(self) -> None:
        if self._auto:
            self.sm.command(self._auto.popleft(), "unattended run")
            return
        self._wait_for_operator()

    def _starting(self) -> None:
        h = self.cell.heater
        h.set_setpoint(self.program.air_c)
        h.enable(True)
        if self.record.started_s is None:
            first = next((r for r in self.journal.records if r.get("what") == "started"), None)
            if first is None:
                first = self.journal.event(what="started", clock_s=self.cell.clock.now_s())
            # Device time when the ply's run first started (also across a resume).
            self.record.started_s = float(first["clock_s"])
        self.sm.complete("heater on", expected=PackState.STARTING)

    def _execute(self) -> None:
        done = self.journal.completed_steps()
        todo = [s for s in self.program.steps if s.id not in done]
        if not todo:
            self.sm.complete("every step done", expected=PackState.EXECUTE)
            return
        step = todo[0]
        if not self._heater_ready():
            self.sm.command(Command.SUSPEND, "heater below its set-point")
            return
        cut = self.journal.open_step() == step.id
        resume = None
        held, self._resume = self._resume, None
        try:
            if held is not None and held[0] == step.id:
                # Finishing a braked leg moves a robot: a fault there is the step's, too.
                resume = self._continue_from(held[1])
            if cut and resume is None:
                self._back_to_start(step)
            self._run_step(step, resume)
        except Interrupt as stop:
            self._interrupted(step, stop)
            return
        except HalError as exc:
            self._brake_all()
            self._raise_intervention(step, "device", str(exc), None)
            self._command_if_allowed(Command.HOLD, f"device fault in {step.id}")
            return
        defect = self.monitor.after_step(step, self)
        if defect is not None:
            # A stroke whose force went wrong is rolled again; the rest needs a person.
            if defect.kind == "force" and self._repairs.get(step.id, 0) < MAX_REPAIRS:
                self._repairs[step.id] = self._repairs.get(step.id, 0) + 1
                self.record.repairs += 1
                self.journal.event(what="repair", step=step.id, defect=defect.kind,
                                   message=defect.message)  # fmt: skip
                return  # the step stays open: it is retraced and run again
            self._raise_intervention(step, defect.kind, defect.message, defect.evidence,
                                     defect.role)  # fmt: skip
            self._command_if_allowed(Command.HOLD, f"{defect.kind} in {step.id}")
            return
        self.journal.done(step.id, t_s=round(self.elapsed_s(), 4))
        self.record.steps_done.append(step.id)
        for c in self._commands():
            self._apply(c)

    def _completing(self) -> None:
        self.cell.heater.enable(False)
        for role in ROBOTS:
            self._set_mode(role, POSITION)
        self.record.ended_s = self.cell.clock.now_s()
        self.journal.event(what="completed", clock_s=self.record.ended_s)
        self.sm.complete("ply laid", expected=PackState.COMPLETING)

    def _braking_state(self) -> None:
        state = self.sm.state
        self._brake_all()
        self.sm.complete("robots at rest", expected=state)

    def _held(self) -> None:
        self._wait_for_operator()

    def _unholding(self) -> None:
        if self._open is not None:
            # An open intervention needs its acknowledgement before the cell moves again.
            self.journal.event(
                what="refused",
                command="unhold",
                reason=f"intervention {self._open.id} is not acknowledged",
            )
            self._back_to_held("intervention not acknowledged")
            return
        self.cell.bring_up()
        for role, gripper in self.cell.grippers.items():
            # A person put a slipped ply edge back between the fingers: take it again.
            if self._holding.get(role) and gripper.grip_state() is not GripState.HOLDING:
                if gripper.close_fingers() is not GripState.HOLDING:
                    d = self.monitor.grip_defect(role, gripper.grip_state())
                    self._raise_intervention(None, d.kind, d.message, None, role)
                    self._back_to_held("the grip is still empty")
                    return
        self.sm.complete("devices ready", expected=PackState.UNHOLDING)

    def _back_to_held(self, reason: str) -> None:
        """From Unholding, nothing moved yet, back to Held: through Execute to Holding.

        The state model accepts no Hold in Unholding (PackML), so the way back is the one a
        completed Unholding takes, held at once.
        """
        self.sm.complete(f"nothing moved: {reason}", expected=PackState.UNHOLDING)
        self.sm.command(Command.HOLD, reason)

    def _suspended(self) -> None:
        if self._heater_ready():
            self.sm.command(Command.UNSUSPEND, "heater at its set-point")
            return
        if self.elapsed_s() > HEATER_TIMEOUT_S + (self.record.started_s or 0.0):
            self._raise_intervention(None, "heater", "the heater did not reach its set-point "
                                     f"within {HEATER_TIMEOUT_S:g} s", None)  # fmt: skip
            self._command_if_allowed(Command.HOLD, "heater")
            return
        for c in self._commands():
            self._apply(c)
        self.cell.clock.sleep(TICK_S * 10)

    def _unsuspending(self) -> None:
        self.sm.complete("resuming", expected=PackState.UNSUSPENDING)

    def _aborting(self) -> None:
        self._brake_all()
        try:
            self.cell.heater.enable(False)
        except HalError as exc:
            log.error("heater off during abort failed: %s", exc)
        self.sm.complete("robots braked, heater off", expected=PackState.ABORTING)

    def _aborted(self) -> None:
        self._wait_for_operator()

    def _clearing(self) -> None:
        self.cell.bring_up()
        self.sm.complete("devices recovered", expected=PackState.CLEARING)

    # -- steps -----------------------------------------------------------------------------

    def _heater_ready(self) -> bool:
        h = self.cell.heater
        return h.is_enabled() and abs(h.temperature_c() - h.setpoint_c()) <= HEATER_BAND_C

    def _command_if_allowed(self, cmd: Command, reason: str) -> None:
        if cmd in self.sm.allowed():
            self.sm.command(cmd, reason)

    def _interrupted(self, step: Step, stop: Interrupt) -> None:
        if step.kind == "grasp" and stop.progress is not None:
            self._resume = (step.id, stop.progress)
        if stop.defect is not None:
            d = stop.defect
            self._raise_intervention(step, d.kind, d.message, d.evidence, d.role)
        self._command_if_allowed(stop.command, stop.reason)

    @property
    def open_intervention(self) -> Intervention | None:
        """The intervention waiting for its acknowledgement, if any."""
        return self._open

    def _raise_intervention(
        self, step: Step | None, kind: str, message: str, evidence, role: str | None = None
    ) -> None:
        if step is not None:
            tries = sum(1 for i in self.record.interventions if i.step == step.id)
            if tries >= MAX_INTERVENTIONS_PER_STEP:
                self.journal.event(what="giving up", step=step.id, message=message)
                self._command_if_allowed(
                    Command.ABORT, f"{step.id}: {tries} interventions did not clear {kind}"
                )
                return
        iv = Intervention(
            id=len(self.record.interventions) + 1,
            stage=step.stage if step else 0,
            step=step.id if step else "",
            kind=kind,
            message=message,
            evidence=str(evidence) if evidence else None,
            t_s=round(self.elapsed_s(), 4),
            role=role,
        )
        self.record.interventions.append(iv)
        self._open = iv
        self.journal.event(what="intervention", intervention=iv.to_json())
        log.warning("intervention %d (%s, %s): %s", iv.id, kind, iv.step, message)

    def _poll_during_step(self) -> None:
        for c in self._commands():
            if c.name in ("hold", "stop", "abort", "suspend"):
                raise Interrupt(Command.parse(c.name), "operator")
            self._apply(c)

    def _run_step(self, step: Step, progress: _Progress | None = None) -> None:
        """Run a step's actions, each robot's in order, none before its plan time.

        ``progress`` continues a step held midway (see :meth:`_continue_from`).
        """
        self.journal.intent(step.id, stage=step.stage, step_kind=step.kind)
        clock = self.cell.clock
        if progress is None:
            progress = _Progress(
                queues={r: deque(step.actions.get(r, ())) for r in ROBOTS},
                running={r: None for r in ROBOTS},
                counters={r: 0 for r in ROBOTS},
                t_start=clock.now_s(),
                step_t0_s=step.t0_s,
            )
            self.monitor.begin_step(step)
        queues, running, counters = progress.queues, progress.running, progress.counters
        for hook in self.step_hooks:
            hook(step, clock.now_s())
        next_grip = 0.0
        try:
            while True:
                self._poll_during_step()
                busy = False
                for role in ROBOTS:
                    robot = self.cell.robots[role]
                    if running[role] is not None:
                        if robot.motion_status().moving:
                            busy = True
                            continue
                        robot.wait(0.0)  # raises if it did not settle or faulted
                        running[role] = None
                    q = queues[role]
                    if not q:
                        continue
                    busy = True
                    a = q[0]
                    if clock.now_s() - progress.t_start < a.t0_s - step.t0_s - 1e-9:
                        continue
                    q.popleft()
                    if isinstance(a, Motion):
                        self._start_motion(step, role, counters[role], a)
                        running[role] = a
                        counters[role] += 1
                    elif isinstance(a, GripperCommand):
                        try:
                            self._gripper(role, a)
                        except Interrupt:
                            q.appendleft(a)  # closed on nothing: close again once repaired
                            self.cell.grippers[role].open_fingers()
                            self._holding[role] = False
                            raise
                    elif isinstance(a, ModeChange):
                        self._set_mode(role, a.mode)
                drape = running["drape"]
                if drape is not None and drape.action == "roll":
                    f = self.monitor.sample_roll(step, self.cell.robots["drape"], clock.now_s())
                    if f is not None:
                        self._force_loop(f, clock.now_s())
                if clock.now_s() >= next_grip:
                    next_grip = clock.now_s() + GRIP_CHECK_S
                    self._check_grips(step)
                if not busy:
                    return
                for hook in self.tick_hooks:
                    hook(step, clock.now_s())
                clock.sleep(TICK_S)
        except Interrupt as stop:
            stop.progress = progress
            raise

    def _continue_from(self, progress: _Progress) -> _Progress:
        """Pick a held grasp step up where it stopped.

        A grasping robot braked in the middle of a leg finishes it with a join leg from where
        it stands to the leg's end: the planned legs are straight lines in joint space, so the
        join runs along the same line. The step's clock restarts at the next action.
        """
        for role, m in progress.running.items():
            if m is None:
                continue
            robot = self.cell.robots[role]
            self._set_mode(role, m.mode)
            join = join_leg(robot.commanded_position(), m.trajectory.positions_rad[-1],
                            self.limits)  # fmt: skip
            if join is not None:
                robot.execute(join)
            progress.running[role] = None
        pending = [q[0].t0_s for q in progress.queues.values() if q]
        if pending:
            progress.t_start = self.cell.clock.now_s() - (min(pending) - progress.step_t0_s)
        return progress

    def _force_loop(self, force_n: float, t_s: float) -> None:
        """Hold the roller's mean force at its set-point by moving the feed-forward force."""
        self._ff_samples.append(force_n)
        if t_s < self._ff_next:
            return
        self._ff_next = t_s + FORCE_LOOP_PERIOD_S
        target = self.program.drape_force_n
        err = target - float(np.mean(self._ff_samples))
        self._ff_samples.clear()
        ff = float(
            np.clip(
                self._ff_n + FORCE_LOOP_GAIN * err,
                target * (1 - FORCE_LOOP_RANGE),
                target * (1 + FORCE_LOOP_RANGE),
            )
        )
        if abs(ff - self._ff_n) > 1e-3:
            self.cell.robots["drape"].set_contact_force(ff)
            self._ff_n = ff

    def _start_motion(self, step: Step, role: str, index: int, m: Motion) -> None:
        robot = self.cell.robots[role]
        self._set_mode(role, m.mode)
        q0 = np.asarray(m.trajectory.positions_rad[0])
        q_now = robot.commanded_position()
        gap = float(np.max(np.abs(q_now - q0)))
        if gap > JOIN_TOLERANCE_RAD:
            join = join_leg(q_now, q0, self.limits)
            if join is not None:
                robot.execute(join)
            gap = float(np.max(np.abs(robot.commanded_position() - q0)))
        self.record.max_start_gap_rad = max(self.record.max_start_gap_rad, gap)
        self.journal.append("motion", step=step.id, role=role, index=index,
                            t_s=round(self.elapsed_s(), 4))  # fmt: skip
        robot.start(m.trajectory)
        if m.action == "roll":
            self.monitor.begin_roll(step, self.cell.clock.now_s())

    def _gripper(self, role: str, g: GripperCommand) -> None:
        gripper = self.cell.grippers[role]
        if g.command == "open":
            self._holding[role] = False
            gripper.open_fingers()
        elif g.command == "close":
            state = gripper.close_fingers()
            self._holding[role] = True
            if state is not GripState.HOLDING:
                d = self.monitor.grip_defect(role, state)
                raise Interrupt(Command.HOLD, d.message, d)
        elif g.command == "air_jet":
            gripper.air_pulse(g.duration_s)

    def _check_grips(self, step: Step) -> None:
        for role, gripper in self.cell.grippers.items():
            if self._holding.get(role):
                state = gripper.grip_state()
                if state is not GripState.HOLDING:
                    d = self.monitor.grip_defect(role, state)
                    raise Interrupt(Command.HOLD, d.message, d)

    def _set_mode(self, role: str, mode: str) -> None:
        if self._mode.get(role) == mode:
            return
        robot = self.cell.robots[role]
        if mode == POSITION:
            robot.set_impedance(None)
        elif mode == PRESS:
            robot.set_impedance(ImpedanceCommand(self.program.stiffness_n_m, self._ff_n))
        elif role == "drape":
            robot.set_impedance(ImpedanceCommand(self.program.stiffness_n_m, 0.0))
        else:
            robot.set_impedance(ImpedanceCommand(np.full(3, GRASP_COMPLIANCE_N_M), 0.0))
        self._mode[role] = mode

    def _brake_all(self) -> None:
        for robot in self.cell.robots.values():
            try:
                robot.stop()
            except HalError as exc:
                log.error("%s: stop failed: %s", robot.name, exc)
        for robot in self.cell.robots.values():
            try:
                if robot.motion_status().moving:
                    robot.wait()
            except HalError as exc:
                log.error("%s: braking did not end cleanly: %s", robot.name, exc)

    def _watched(self, robot: Robot, trajectory: JointTrajectory) -> None:
        """Run a motion of the manager's own to its end, listening to the operator meanwhile.

        A Hold, Stop, Abort or Suspend interrupts it like any step's motion (the arm is then
        braked by the state it leads to).
        """
        robot.start(trajectory)
        while robot.motion_status().moving:
            self._poll_during_step()
            self.cell.clock.sleep(TICK_S)
        robot.wait()

    def _back_to_start(self, step: Step) -> None:
        """Take every robot back along the way it came in a cut step, to the step's start.

        Which motion each robot was in comes from the journal (the last motion record of the
        step); where along the way, from the arm's measured position (the nearest knot of the
        motions up to that one). The way back runs without a contact force: the roller comes
        off the ply as it went on.
        """
        self._brake_all()
        started = {}
        for rec in self.journal.records:
            if rec["kind"] == "motion" and rec.get("step") == step.id:
                started[rec["role"]] = int(rec["index"])
        for role in ROBOTS:
            motions = [a for a in step.actions.get(role, ()) if isinstance(a, Motion)]
            k = started.get(role)
            if k is None or not motions:
                continue
            robot = self.cell.robots[role]
            q_now = robot.joint_state().positions_rad
            # The way it came: every knot of the step's motions up to the cut one. A run cut
            # while already going back is somewhere along it too, so the nearest knot of all
            # of them is where it stands.
            P = np.concatenate([m.trajectory.positions_rad for m in motions[: k + 1]])
            i = int(np.argmin(np.max(np.abs(P - q_now), axis=1)))
            path = [q_now, *P[: i + 1][::-1]]
            if role == "drape" or self._mode.get(role) == COMPLY:
                self._set_mode(role, COMPLY)
            else:
                self._set_mode(role, POSITION)
            back = retrace(np.array(path), self.limits)
            if back is not None:
                self._watched(robot, back)
            self._set_mode(role, POSITION)
            self.journal.event(what="retraced", step=step.id, role=role, motion=k, knot=i)
