"""Set up and run one ``layup run``: the run folder, the cell, the faults, the summary.

A run folder holds ``run.json`` (what was asked: config, plan, faults, script, seed), the
journal, intervention pictures and ``summary.json``. Everything a resume needs is there.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cell.execution.journal import Journal
from plans.errors import LayupError

log = logging.getLogger(__name__)

RUN_FILE = "run.json"
JOURNAL_FILE = "journal.jsonl"


@dataclass
class RunSetup:
    """What a run was asked to do, as saved in its folder."""

    run_dir: Path
    config: str
    plan: str
    faults: str | None = None
    script: str | None = None
    seed: int = 0
    in_process: bool = False
    camera_check: bool = True
    emulated_operator: bool = False
    register: bool = True
    video: bool = False
    resumed: bool = False

    @classmethod
    def new(cls, config: Path, plan: Path, run_dir: Path, **kw) -> RunSetup:
        """A new run; refuses a run folder that already holds a run."""
        if (run_dir / JOURNAL_FILE).exists():
            raise LayupError(f"{run_dir} already holds a run; continue it with "
                             f"'layup run --resume {run_dir}' or choose another --out")  # fmt: skip
        setup = cls(run_dir, str(config.resolve()), str(plan.resolve()), **kw)
        setup.validate()
        run_dir.mkdir(parents=True, exist_ok=True)
        _save(setup)
        return setup

    @classmethod
    def from_run_dir(cls, run_dir: Path) -> RunSetup:
        """The run saved in ``run_dir``, to resume."""
        p = run_dir / RUN_FILE
        if not p.is_file():
            raise LayupError(f"{run_dir} holds no run ({RUN_FILE} missing); start one with "
                             "'layup run CONFIG PLAN_DIR --out RUN_DIR'")  # fmt: skip
        try:
            d = json.loads(p.read_text())
        except ValueError as exc:
            raise LayupError(f"{p}: not readable JSON ({exc})") from None
        d["run_dir"] = run_dir
        d["resumed"] = True
        setup = cls(**d)
        setup.validate()
        return setup

    def validate(self) -> None:
        """Load everything once so that bad input fails before anything moves."""
        self.load()

    def load(self):
        """``(config, bundle, program, faults, script)``, each refused with one line if bad."""
        from cell.config import load_config
        from cell.execution.operator import parse_script
        from cell.execution.program import build_program
        from cell.faultspec import parse_fault_spec
        from plans.motion.bundle import load_bundle

        config = load_config(self.config)
        bundle = load_bundle(self.plan)
        program = build_program(bundle)
        faults = parse_fault_spec(self.faults) if self.faults else None
        script = parse_script(self.script) if self.script else []
        return config, bundle, program, faults, script


def _emulated(config) -> bool:
    drivers = {spec.driver.split(".")[0] for spec in config.devices.values()}
    if drivers == {"pybullet"}:
        return True
    if "pybullet" in drivers:
        raise LayupError("the configuration mixes emulated (pybullet.*) and real devices; "
                         "a cell is either emulated or real")  # fmt: skip
    return False


def T_world_mold(bundle) -> np.ndarray:
    """Where ``bundle`` has the mold in the world, 4x4.

    The world is the nominal mold frame (the emulator's, and a real cell's by definition of
    its configured robot poses); a registered bundle is planned for the mold displaced by its
    ``registration.T_nominal_measured``.
    """
    reg = bundle.manifest.get("registration") or {}
    return np.asarray(reg.get("T_nominal_measured", np.eye(4)), float)


def _emulator_inputs(config, bundle, seed: int, ply: bool = True, ply_at_start: bool = True):
    """World options, robot poses and start joints for an emulated run of ``bundle``."""
    from sim.world import WorldOptions

    mold = bundle.manifest["mold"]
    if not str(mold.get("source", "")).startswith("builtin:"):
        raise LayupError(f"the emulator builds built-in molds only; this plan's mold is "
                         f"{mold.get('source')}")  # fmt: skip
    roles = config.plan_roles
    T = T_world_mold(bundle)
    poses = {roles[r]: T @ bundle.T_mold_robot(r) for r in roles}
    q0 = {roles[r]: np.asarray(bundle.manifest["robots"][r]["home_q_rad"]) for r in roles}
    # The emulated ply is the plan's: the job the bundle was planned from, not the mold's
    # built-in one.
    opts = WorldOptions(mold=mold["name"], job=bundle.manifest["job"].get("source") or None,
                        seed=seed, ply_worker=ply, ply=ply, ply_at_start=ply_at_start)  # fmt: skip
    return opts, poses, q0


class InProcessCell:
    """An emulated cell in this process: the world, its fakes and its clock.

    Fast to start, but it dies with the process: a crash cannot be resumed from it.
    """

    def __init__(self, config, bundle, seed: int, ply: bool = True,
                 ply_at_start: bool = True) -> None:  # fmt: skip
        from cell.config import build_cell
        from drivers.pybullet.clock import SimClock
        from drivers.pybullet.worlds import world_for_config

        opts, poses, q0 = _emulator_inputs(config, bundle, seed, ply, ply_at_start)
        self.world = world_for_config(config, opts, poses=poses, q0=q0)
        self.devices = build_cell(config, world=self.world)
        self.clock = SimClock(self.world)

    def call(self, name: str, *args):
        """A world method, by name (as the out-of-process cell serves them)."""
        return getattr(self.world, name)(*args)

    def inject(self, fault, at_s: float | None = None) -> None:
        """Inject an emulator fault now or at emulator time ``at_s``."""
        self.world.inject(fault, at_s)

    def tcp(self, arm: str) -> np.ndarray:
        """An arm's TCP pose in the world, 4x4 (what a person at the cell sees)."""
        with self.world.lock:
            return self.world.arms[arm].T_world_tcp()

    def close(self, shutdown: bool = True) -> None:
        """Close the devices and the world."""
        for d in self.devices.values():
            d.close()
        self.world.close()


def emulated_cell(config, bundle, seed: int, offset=None, ply: bool = True):
    """An emulated cell in this process for ``bundle``, its devices up: ``(emu, cell)``.

    ``offset`` ``(dx_m, dy_m, dyaw_rad)`` misplaces the emulated mold first (the mold
    misplacement fault). Refuses a configuration that is not emulated.
    """
    from cell.execution.cell import Cell
    from sim import faults as flt

    if not _emulated(config):
        raise LayupError("registering a real cell needs its drivers' motion hooks, which "
                         "no real robot driver implements yet; use an emulated configuration")
    emu = InProcessCell(config, bundle, seed, ply=ply)
    try:
        if offset is not None:
            dx, dy, dyaw = offset
            emu.world.set_mold_pose(emu.world.T_world_mold_nominal
                                    @ flt.MoldMisplacement(dx, dy, 0.0, dyaw).offset())  # fmt: skip
        T = T_world_mold(bundle)
        poses = {r: T @ bundle.T_mold_robot(r) for r in config.plan_roles}
        cell = Cell.from_config(config, emu.devices, emu.clock, T_world_robot=poses)
        cell.bring_up()
    except BaseException:
        emu.close()
        raise
    return emu, cell


class RemoteCell:
    """An emulated cell in a process of its own (``cell.emulated``): it survives a crash here.

    A new run launches it; a resumed run reconnects to the one its folder names.
    """

    def __init__(self, config, bundle, seed: int, run_dir: Path, resume: bool,
                 ply_at_start: bool = True) -> None:  # fmt: skip
        from cell.emulated import EmulatorSpec, connect, launch

        if resume:
            self.handle = connect(run_dir)
        else:
            opts, poses, q0 = _emulator_inputs(config, bundle, seed, ply_at_start=ply_at_start)
            self.handle = launch(EmulatorSpec(config.source, opts, poses, q0), run_dir)
        self.devices = self.handle.devices(config)
        self.clock = self.handle.clock()

    def call(self, name: str, *args):
        """A world method, by name."""
        return self.handle.emulator.call(name, *args)

    def inject(self, fault, at_s: float | None = None) -> None:
        """Inject an emulator fault now or at emulator time ``at_s``."""
        self.handle.emulator.inject(fault, at_s)

    def tcp(self, arm: str) -> np.ndarray:
        """An arm's TCP pose in the world, 4x4."""
        return np.asarray(self.handle.emulator.T_world_tcp(arm))

    def close(self, shutdown: bool = True) -> None:
        """Disconnect; with ``shutdown``, also end the emulated cell's process."""
        for d in self.devices.values():
            d.close()
        if shutdown:
            self.handle.shutdown()
        else:
            self.handle.close()


def _load_ply(emu, config, bundle) -> None:
    """Emulate the operator loading the ply: its first grasp points held where planned.

    The plan's first stage takes each grasping robot's grasp point at the location the grasp
    plan gives (mold frame); the operator holds the two edge nodes there, one link apart along
    the edge, until the gripper closes on them.
    """
    path = Path(bundle.folder) / "grasp.json"
    if not path.is_file():
        return
    plan = json.loads(path.read_text())
    grippers = {s.mounted_on: s.name for s in config.of_kind("gripper")}
    with np.load(Path(bundle.folder) / "drape.npz") as d:
        draped = d["nodes"]
    for robot in plan.get("robots_plan", []):
        first = robot["stages"][0]
        nodes = np.asarray(first["nodes"], int)
        half = 0.5 * (draped[tuple(nodes[1])] - draped[tuple(nodes[0])])
        centre = np.asarray(first["location_m"], float)
        p_mold = np.stack([centre - half, centre + half])
        T = T_world_mold(bundle)
        p_world = p_mold @ T[:3, :3].T + T[:3, 3]
        emu.call("present_ply", grippers[config.plan_roles[robot["name"]]], nodes, p_world)


def execute(setup: RunSetup, console=None, progress=None) -> dict:
    """Run (or resume) and return the summary.

    A new run first registers the mold and re-plans for it (``setup.register``): the ply is
    loaded after that, as in a real cell's setup phase. The registered bundle, in the run
    folder's ``plan/``, is what the run executes and what a resume reads. ``console`` (a
    ``cell.console.server.RunConsole``) serves the operator console while the manager runs;
    ``progress(what, fraction)`` is told the share of steps done as each step starts.
    """
    from cell.execution.cell import Cell
    from cell.execution.manager import ExecutionManager
    from cell.execution.monitor import Monitor
    from cell.execution.operator import OperatorInput

    config, bundle, program, faults, script = setup.load()
    if not _emulated(config):
        raise LayupError("running a real cell needs its drivers' motion hooks, which no real "
                         "robot driver implements yet; use an emulated configuration")  # fmt: skip
    journal = Journal.open(setup.run_dir / JOURNAL_FILE)
    registered = next((r for r in journal.records if r.get("what") == "registered"), None)
    if registered is not None and setup.plan != registered["plan"]:
        # Cut between the registration's record and run.json's update: finish the update.
        setup.plan = registered["plan"]
        _save(setup)
        config, bundle, program, faults, script = setup.load()
    defer_ply = setup.register and registered is None
    if setup.in_process:
        emu = InProcessCell(config, bundle, setup.seed, ply_at_start=not defer_ply)
    else:
        emu = RemoteCell(config, bundle, setup.seed, setup.run_dir, setup.resumed,
                         ply_at_start=not defer_ply)  # fmt: skip
    try:
        wiring = _FaultWiring(emu, faults, journal, config) if faults is not None else None
        if wiring is not None:
            if any(e.kind == "crash" for e in faults.entries) and setup.in_process:
                raise LayupError("a crash fault needs the emulated cell in its own process; "
                                 "drop --in-process")  # fmt: skip
            wiring.start_faults(emu.clock.now_s())
        if defer_ply:
            emu.clock.sleep(0.01)  # the start-of-run faults (a misplaced mold) take effect
            bundle, program = _register(setup, config, bundle, emu, journal)
            emu.call("load_ply")
        if not any(r.get("what") == "ply_loaded" for r in journal.records):
            _load_ply(emu, config, bundle)
            journal.event(what="ply_loaded")
        T_wm = T_world_mold(bundle)
        poses = {r: T_wm @ bundle.T_mold_robot(r) for r in config.plan_roles}
        cell = Cell.from_config(config, emu.devices, emu.clock, T_world_robot=poses)
        cell.check_placement(T_wm, {r: bundle.T_mold_robot(r) for r in cell.robots})
        with np.load(Path(bundle.folder) / "drape.npz") as d:
            nodes, stage, link = d["nodes"], d["stage"], float(d["link_m"])
        from cell.commands.register import bundle_mold

        mold = bundle_mold(bundle)
        evidence = setup.run_dir / "evidence"
        monitor = Monitor(program.drape_force_n, mold, T_wm, nodes, stage, link,
                          evidence, camera_check=setup.camera_check)  # fmt: skip
        operator = (EmulatedOperator(script, emu, config, bundle) if setup.emulated_operator
                    else OperatorInput(script))  # fmt: skip
        commands = console.wrap(operator) if console is not None else operator
        manager = ExecutionManager(cell, program, bundle.limits, journal, commands, monitor,
                                   evidence)  # fmt: skip
        if isinstance(operator, EmulatedOperator):
            operator.manager = manager
        if wiring is not None:
            wiring.install(manager)
        from cell.report.recorder import Recorder

        # Telemetry for the run report (HAL reads at 5 Hz of cell time); with ``video``, also
        # pictures of the emulated cell (about 50 ms of rendering each).
        picture = (lambda: emu.call("picture", 480, 360)) if setup.video else None
        recorder = Recorder(setup.run_dir, picture=picture).install(manager)
        if progress is not None:
            total = max(1, len(program.steps))
            manager.step_hooks.append(lambda step, t_s: progress(
                "layup", len(journal.completed_steps()) / total))  # fmt: skip
        # The operator console serves while the manager runs, and only then.
        if console is not None:
            console.start(manager, Path(bundle.folder))
        try:
            record = manager.run()
        finally:
            recorder.close()
            if console is not None:
                console.stop()
        summary = _summary(manager, record, program, emu, journal)
        reg_file = Path(bundle.folder) / "registration.json"
        if setup.register and reg_file.is_file():
            reg = json.loads(reg_file.read_text())
            summary["registration"] = {k: reg[k] for k in ("estimated", "camera_only",
                                       "touch_points", "replanned", "time_s")}  # fmt: skip
        # For the run's record only (crash benchmarks compare it): the emulated ply as laid.
        snap = emu.call("ply_snapshot")
        np.savez_compressed(setup.run_dir / "ply_final.npz", **snap)
        return summary
    finally:
        journal.close()
        emu.close()


def _register(setup: RunSetup, config, bundle, emu, journal):
    """Register the mold, re-plan into ``RUN_DIR/plan`` and make the run use that bundle.

    Returns the registered ``(bundle, program)``. ``run.json`` then names the registered
    bundle, so that a resumed run continues with it.
    """
    from cell.commands.register import register_and_replan
    from cell.execution.cell import Cell
    from cell.execution.program import build_program
    from plans.motion.bundle import load_bundle

    T = T_world_mold(bundle)
    poses = {r: T @ bundle.T_mold_robot(r) for r in config.plan_roles}
    cell = Cell.from_config(config, emu.devices, emu.clock, T_world_robot=poses)
    cell.bring_up()
    out = setup.run_dir / "plan"
    result = register_and_replan(cell, bundle, out, setup.seed,
                                 lambda m: log.info("setup: %s", m))  # fmt: skip
    # The journal first: a run cut after it resumes with the registered bundle (and fixes
    # run.json), one cut before it registers again from the bundle run.json still names.
    journal.event(what="registered", estimated=result["estimated"],
                  replanned=result["replanned"], plan=str(out.resolve()),
                  setup_s=result["time_s"])  # fmt: skip
    setup.plan = str(out.resolve())
    _save(setup)
    bundle = load_bundle(out)
    return bundle, build_program(bundle)


def _save(setup: RunSetup) -> None:
    """Write ``run.json`` for ``setup`` (what a resume reads)."""
    d = asdict(setup)
    d["run_dir"] = str(Path(setup.run_dir).resolve())
    d.pop("resumed")
    (Path(setup.run_dir) / RUN_FILE).write_text(json.dumps(d, indent=2) + "\n")


class EmulatedOperator:
    """The person at an emulated cell: does what an intervention asks, then lets it go on.

    When the cell holds with an intervention, this operator repairs it in the emulated world
    as a person would at the cell (a slipped ply edge is put back between the gripper's
    fingers, a wrinkle is pressed down by hand), takes ``repair_s`` of cell time doing it, then
    acknowledges and unholds. Scripted commands still come as scripted. It exists for
    unattended emulated runs (benchmarks, the demo); execution cannot tell it from a person.
    """

    def __init__(self, script, emu, config, bundle, repair_s: float = 20.0) -> None:
        from cell.execution.operator import OperatorInput

        self._inner = OperatorInput(script)
        self.emu, self.config, self.bundle = emu, config, bundle
        self.repair_s = float(repair_s)
        self.manager = None
        self._working: tuple[int, float] | None = None
        path = Path(bundle.folder) / "grasp.json"
        self._grasps = json.loads(path.read_text()).get("robots_plan", []) if path.is_file() else []
        self.repairs: list[dict] = []

    def send(self, command) -> None:
        """Queue a command, as a console would."""
        self._inner.send(command)

    def poll(self, elapsed_s: float):
        """Scripted commands due, plus this person's acknowledgement once a repair is done."""
        from cell.execution.operator import OperatorCommand
        from cell.execution.packml import PackState

        out = self._inner.poll(elapsed_s)
        m = self.manager
        iv = m.open_intervention if m is not None else None
        if m is None or m.sm.state is not PackState.HELD:
            return out
        if iv is None:
            if self._working is None:
                out.append(OperatorCommand("unhold"))
            return out
        if self._working is None or self._working[0] != iv.id:
            self._repair(iv)
            self._working = (iv.id, elapsed_s + self.repair_s)
        elif elapsed_s >= self._working[1]:
            out += [OperatorCommand("acknowledge"), OperatorCommand("unhold")]
            self._working = None
        return out

    @property
    def exhausted(self) -> bool:
        """Nothing more will come: no script left and no intervention being repaired."""
        m = self.manager
        held = m is not None and m.open_intervention is not None
        return self._inner.exhausted and not held

    def _repair(self, iv) -> None:
        done = "looked, nothing to repair by hand"
        if iv.kind == "slip" and iv.role:
            done = self._present(iv.role, iv.stage)
        elif iv.kind == "standoff":
            n = self.emu.call("press_wrinkles_by_hand")
            done = f"pressed {n} wrinkled nodes onto the mold by hand"
        self.repairs.append({"intervention": iv.id, "kind": iv.kind, "done": done})
        log.info("emulated operator, intervention %d: %s", iv.id, done)

    def _present(self, role: str, stage: int) -> str:
        plan = next((r for r in self._grasps if r["name"] == role), None)
        if plan is None:
            return "no grasp plan for the robot"
        stages = [s for s in plan["stages"] if s["stage"] <= max(stage, 1)]
        if not stages:
            return "no grasp in the plan yet"
        nodes = np.asarray(stages[-1]["nodes"], int)
        robot = self.config.plan_roles[role]
        gripper = next(s.name for s in self.config.of_kind("gripper") if s.mounted_on == robot)
        with np.load(Path(self.bundle.folder) / "drape.npz") as d:
            draped = d["nodes"]
        half = T_world_mold(self.bundle)[:3, :3] @ (
            0.5 * (draped[tuple(nodes[1])] - draped[tuple(nodes[0])]))
        tcp = self.emu.tcp(robot)[:3, 3]
        self.emu.call("present_ply", gripper, nodes, np.stack([tcp - half, tcp + half]))
        return f"put nodes {nodes.tolist()} back between the fingers of {gripper}"


class _FaultWiring:
    """Injects a fault plan's faults into the emulator as their stages begin.

    Times count from the start of the stage's first step (a wrinkle's, and a force spike's
    given a stroke, from the start of that stroke's roll); devices are named by plan role. A
    crash kills this process with SIGKILL, as a power cut would: the run is then resumed with
    ``layup run --resume``.
    """

    def __init__(self, emu, faults, journal, config) -> None:
        self.emu, self.faults, self.journal, self.config = emu, faults, journal, config
        self.manager = None
        self._stages_seen: set[int] = set()
        self._crash_at: float | None = None
        self._done = {r.get("fault") for r in journal.records if r.get("what") == "fault"}

    def start_faults(self, now_s: float) -> None:
        """Inject the start-of-run faults (no stage): before the setup phase sees the cell."""
        for i, e in enumerate(self.faults.entries):
            if e.stage is None:
                self._inject(i, e, now_s)

    def install(self, manager) -> None:
        """Hook into the manager's steps and ticks."""
        self.manager = manager
        manager.step_hooks.append(self._on_step)
        manager.tick_hooks.append(self._on_tick)

    def _on_step(self, step, t_s: float) -> None:
        first = step.stage not in self._stages_seen
        self._stages_seen.add(step.stage)
        for i, e in enumerate(self.faults.entries):
            if e.stage != step.stage:
                continue
            if e.kind == "wrinkle" or (e.kind == "force_spike" and e.params.get("stroke")):
                strokes = [s for s in self.manager.program.steps
                           if s.stage == step.stage and s.kind == "stroke"]  # fmt: skip
                k = int(e.params.get("stroke", 1)) - 1
                if 0 <= k < len(strokes) and strokes[k].id == step.id:
                    roll = next(a for a in step.actions["drape"] if a.action == "roll")
                    self._inject(i, e, t_s + (roll.t0_s - step.t0_s) + e.after_s)
            elif first:
                self._inject(i, e, t_s + e.after_s)

    def _on_tick(self, step, t_s: float) -> None:
        if self._crash_at is not None and t_s >= self._crash_at:
            import os
            import signal

            self.manager.journal.event(what="crash", clock_s=t_s)
            os.kill(os.getpid(), signal.SIGKILL)

    def _inject(self, index: int, e, at_s: float) -> None:
        key = f"{index}:{e.kind}@{e.stage}"
        if key in self._done:
            return  # injected before a crash: a resumed run does not repeat it
        self._done.add(key)
        self.journal.event(what="fault", fault=key, at_s=at_s)
        if e.kind == "crash":
            self._crash_at = at_s
            return
        self.emu.inject(self._fault(e), at_s)

    def _fault(self, e):
        from sim import faults as flt

        p, roles = e.params, self.config.plan_roles
        grippers = {s.mounted_on: s.name for s in self.config.of_kind("gripper")}
        devices = {**roles, "gripper1": grippers[roles["grasp1"]],
                   "gripper2": grippers[roles["grasp2"]],
                   "heater": self.config.of_kind("heater")[0].name,
                   "camera": self.config.of_kind("camera")[0].name}  # fmt: skip
        if e.kind == "grasp_slip":
            return flt.GraspSlip(grippers[roles[p["robot"]]])
        if e.kind == "force_spike":
            return flt.ForceSpike(roles[p.get("robot", "drape")], tuple(p["force_n"]),
                                  float(p["duration_s"]))  # fmt: skip
        if e.kind == "camera_dropout":
            return flt.CameraDropout(devices["camera"], float(p["duration_s"]), p["mode"])
        if e.kind == "device_timeout":
            return flt.DeviceTimeout(devices[p["device"]], float(p["duration_s"]))
        if e.kind == "mold_misplacement":
            return flt.MoldMisplacement(p["dx_m"], p["dy_m"], p["dz_m"], p["dyaw_rad"])
        if e.kind == "wrinkle":
            return flt.Wrinkle(roles["drape"], float(p["height_m"]), float(p["width_m"]),
                               float(p["duration_s"]))  # fmt: skip
        raise LayupError(f"fault kind {e.kind!r} has no emulator mapping")


def _summary(manager, record, program, emu, journal) -> dict:
    forces = [f for v in manager.monitor.forces.values() for f in v]
    dev_max, dev_mean = emu.call("ply_deviation_m")
    done = journal.completed_steps()
    stages_done = sum(
        1 for k in range(1, program.stages + 1)
        if all(s.id in done for s in program.steps if s.stage == k)
    )  # fmt: skip
    cyc = None
    if record.started_s is not None:
        end = record.ended_s if record.ended_s is not None else manager.cell.clock.now_s()
        cyc = end - record.started_s
    per_roll = {k: (float(np.mean(v)), float(np.std(v))) for k, v in manager.monitor.forces.items()
                if len(v)}  # fmt: skip
    return {
        "state": manager.sm.state.value,
        "stages_done": stages_done,
        "stages": program.stages,
        "steps": len(done),
        "steps_total": len(program.steps),
        "events": record.events,
        "interventions": [iv.to_json() for iv in record.interventions],
        "repairs": record.repairs,
        "cycle_time_s": round(cyc, 3) if cyc is not None else None,
        "planned_cycle_time_s": round(program.cycle_time_s, 3),
        "commanded_force_n": program.drape_force_n,
        "mean_roller_force_n": round(float(np.mean(forces)), 3) if forces else None,
        "force_std_n": round(float(np.std(forces)), 3) if forces else None,
        "worst_stroke_force_std_n": round(max(s for _, s in per_roll.values()), 3)
        if per_roll else None,
        "max_ply_deviation_mm": round(dev_max * 1e3, 3),
        "mean_ply_deviation_mm": round(dev_mean * 1e3, 3),
        "max_start_gap_rad": round(record.max_start_gap_rad, 5),
        "strokes": {k: {"mean_n": round(float(np.mean(v)), 2), "std_n": round(float(np.std(v)), 2),
                        "min_n": round(float(np.min(v)), 2), "max_n": round(float(np.max(v)), 2),
                        "samples": len(v)}
                    for k, v in manager.monitor.forces.items() if len(v)},
        "camera_frames": manager.monitor.captures,
    }
