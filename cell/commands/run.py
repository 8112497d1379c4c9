"""``layup run``: run a plan bundle on the cell a configuration describes; resume a cut run.

Wiring only: it loads the configuration, the bundle, the operator script and the fault spec,
brings up the devices (on the emulator: an emulated cell with the robots where the plan puts
them), and hands them to the execution manager. Emulator-only work stays here: injecting the
requested faults at their stages, and measuring the laid ply against the plan for the record.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from plans.errors import LayupError


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``layup run``."""
    p = sub.add_parser(
        "run",
        help="run a plan bundle on the cell (emulated or real), or resume a cut run",
        description="Run the plan written by 'layup plan' on the cell of CONFIG through the "
        "HAL, as a PackML unit with a crash-safe journal in RUN_DIR. 'layup run --resume "
        "RUN_DIR' continues a run that was cut (killed, held, aborted) at its first step not "
        "done.",
    )
    p.add_argument("config", nargs="?", metavar="CONFIG.yaml", help="cell configuration")
    p.add_argument("plan", nargs="?", metavar="PLAN_DIR", help="plan bundle folder")
    p.add_argument("--out", metavar="RUN_DIR", help="run folder (journal, record, pictures)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR")
    p.add_argument("--faults", metavar="SPEC", help="faults to inject (YAML file or inline)")
    p.add_argument("--script", metavar="FILE", help="timed operator commands")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="emulator seed (default 0)")
    p.add_argument("--in-process", action="store_true",
                   help="emulate the cell inside this process (faster start; no crash resume)")
    p.add_argument("--no-camera-check", action="store_true",
                   help="skip the camera's stage-end look (faster; defects go unseen)")
    p.add_argument("--emulated-operator", action="store_true",
                   help="on the emulator, a person repairs what each intervention asks for, "
                   "then acknowledges and unholds (unattended runs)")  # fmt: skip
    p.add_argument("--video", action="store_true",
                   help="on the emulator, also record pictures of the cell for the run "
                   "report's video (2 per second of cell time; slows the run)")  # fmt: skip
    p.add_argument("--no-register", action="store_true",
                   help="skip the setup phase: run the plan for the mold's nominal (or "
                   "already registered) pose without measuring it")  # fmt: skip
    p.add_argument("--console", metavar="HOST:PORT", default="127.0.0.1:0",
                   help="serve the operator console there (default 127.0.0.1 on a free port; "
                   "any other address than loopback needs the token it prints)")  # fmt: skip
    p.add_argument("--no-console", action="store_true", help="serve no operator console")
    p.add_argument("--attended", action="store_true",
                   help="a person is at the console: wait in Held, Suspended, Stopped and "
                   "Aborted for their command instead of returning")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the run's summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handle ``layup run``."""
    from cell.commands.runner import RunSetup, execute

    if args.resume:
        if args.config or args.plan or args.out:
            raise LayupError("--resume RUN_DIR takes no CONFIG, PLAN_DIR or --out; "
                             "they are read from the run folder")  # fmt: skip
        setup = RunSetup.from_run_dir(Path(args.resume))
    else:
        if not (args.config and args.plan and args.out):
            raise LayupError("give CONFIG.yaml PLAN_DIR --out RUN_DIR, or --resume RUN_DIR")
        setup = RunSetup.new(
            Path(args.config), Path(args.plan), Path(args.out), faults=args.faults,
            script=args.script, seed=args.seed, in_process=args.in_process,
            camera_check=not args.no_camera_check, emulated_operator=args.emulated_operator,
            register=not args.no_register, video=args.video,
        )  # fmt: skip
    from cell.commands._common import stage_progress

    console = _console(args, setup.run_dir)
    t0 = time.perf_counter()
    with stage_progress() as progress:
        summary = execute(setup, console, progress=progress)
    summary["wall_s"] = round(time.perf_counter() - t0, 3)
    cyc = summary.get("cycle_time_s") or 0.0
    # Of the execution: the setup phase (registration, re-plan) is not part of the cycle.
    setup_s = (summary.get("registration") or {}).get("time_s", 0.0) or 0.0
    run_s = summary["wall_s"] - setup_s
    summary["realtime_factor"] = round(cyc / run_s, 2) if run_s > 0 else 0
    (setup.run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _table(summary)
    return 0 if summary["state"] in ("Complete", "Held", "Suspended", "Aborted", "Stopped") else 1


def _console(args: argparse.Namespace, run_dir: Path):
    """The operator console ``layup run`` serves (``cell.console``), or None."""
    if args.no_console:
        if args.attended:
            raise LayupError("--attended needs the console: nobody could command the run "
                             "with --no-console")  # fmt: skip
        return None
    from cell.console.server import ConsoleOptions, RunConsole, parse_bind

    host, port = parse_bind(args.console)
    return RunConsole(ConsoleOptions(host, port, attended=args.attended), run_dir)


def _table(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"layup run: {summary['state']}")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    for k, v in summary.items():
        if isinstance(v, list):
            v = len(v)
        if isinstance(v, float):
            v = f"{v:.3f}"
        t.add_row(k, str(v))
    Console().print(t)
