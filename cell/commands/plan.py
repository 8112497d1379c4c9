"""``layup plan``: the whole plan of one ply, as the bundle that ``layup run`` executes.

Drape, grasp plan, placement and motion, in that order, into one folder: what ``layup place``
writes, plus ``plan.json``, ``trajectories.npz``, ``timeline.png`` and ``motion.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from cell.commands._common import add_job_arguments, job_from_args, staged_output
from plans.errors import LayupError
from plans.grasp import GRASP_TIME_LIMIT_S


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``plan`` subcommand."""
    p = sub.add_parser(
        "plan",
        help="plan a ply end to end and write the bundle that 'layup run' executes",
        description="Drape the job, plan the grasps, place the three robots and time their "
        "motions on one clock (TOPP-RA strokes, Ruckig legs). Writes DIR/plan.json (the "
        "manifest), DIR/trajectories.npz (knots per robot), timeline.png and motion.png, "
        "with the drape, grasp and placement files.",
    )
    add_job_arguments(p)
    p.add_argument("--out", metavar="DIR", help="output folder (default: out/<job name>)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--time-limit",
        type=float,
        default=30.0,
        metavar="S",
        help="time limit of each robot's placement search, s (default 30)",
    )
    p.add_argument(
        "--grasp-time-limit",
        type=float,
        default=GRASP_TIME_LIMIT_S,
        metavar="S",
        help="time limit of each grasping robot's grasp search, s (default 60)",
    )
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="a laminate's plies planned at once on this machine (default: one per core, "
        "at most 2)",
    )
    p.add_argument(
        "--cluster",
        metavar="ADDRESS|auto",
        help="plan a laminate's plies on a Dask cluster: its scheduler's address "
        "(tcp://HOST:8786), or auto for a local cluster of --workers processes",
    )
    p.set_defaults(func=run)


@dataclass
class PlannedCell:
    """Everything planned for one ply, and how long each phase took (s)."""

    job: object
    mold: object
    result: object
    cell: object
    problem: object
    grasp: object
    motion: object
    knots: dict
    times_s: dict


def plan_cell(job, time_limit_s: float = 30.0, grasp_time_limit_s: float = GRASP_TIME_LIMIT_S,
              seed: int = 0, log=None, workers: int | None = None) -> PlannedCell:  # fmt: skip
    """Drape, grasp plan, placement and motion of a job; raises a one-line error if infeasible.

    ``workers``: processes of the placement and grasp searches (default: one per core, at
    most two); a laminate's plies are planned with one each, side by side.
    """
    from plans.drape.result import drape_job
    from plans.grasp.plan import grasp_planner
    from plans.motion.bundle import plan_knots
    from plans.motion.schedule import plan_motion
    from plans.placement.cell import place_cell
    from plans.placement.reach import check_mold_reach
    from plans.robot.capability import default_cache_path, load_or_build
    from plans.robot.model import Iiwa14

    say = log or (lambda msg: None)
    times = {}
    t = time.perf_counter()
    say("draping")
    mold, result = drape_job(job, reach_check=check_mold_reach)
    times["drape_s"] = time.perf_counter() - t
    cmap = load_or_build(default_cache_path(), Iiwa14())
    t = time.perf_counter()
    say("placing the draping robot, planning the grasps around it, placing the grasping robots")
    cell = place_cell(
        mold,
        result,
        cmap,
        time_limit_s=time_limit_s,
        seed=seed,
        speed_mps=job.process.roller_speed_mps,
        force_n=job.process.drape_force_n,
        workers=workers,
        grasp_planner=grasp_planner(
            result, mold.distance_field(), job.material, grasp_time_limit_s, workers
        ),
    )
    problem, grasp = cell.grasp
    elapsed = time.perf_counter() - t
    # The grasp search runs inside the placement (around the placed draping arm).
    times["grasp_s"] = float(grasp.summary(problem.partition).get("time_s", 0.0) or 0.0)
    times["placement_s"] = max(0.0, elapsed - times["grasp_s"])
    t = time.perf_counter()
    say("timing the motions of all three robots")
    motion = plan_motion(mold, result, cell, grasp.to_json(problem), job.process.roller_speed_mps)
    knots = plan_knots(motion)
    times["motion_s"] = time.perf_counter() - t
    return PlannedCell(job, mold, result, cell, problem, grasp, motion, knots, times)


def write_plan(folder: Path, pc: PlannedCell, extra: dict | None = None) -> dict:
    """Write the bundle and its pictures into ``folder``; return the manifest.

    ``extra`` goes into the manifest too (a laminate's ply says which it is).

    The data files first; then the pictures, half of them in a forked process beside this
    one (matplotlib takes seconds a picture; the two halves take about as long).
    """
    from plans.motion.bundle import manifest, write_bundle
    from plans.placement.output import plot_layout, save_joint_paths, save_placements
    from plans.plots import plot_drape, plot_grasp_energy, plot_grasp_strip

    pc.result.save(folder / "drape.npz")
    pc.grasp.save(folder / "grasp.json", pc.problem)
    save_placements(pc.cell, folder / "placements.json")
    save_joint_paths(pc.cell, folder / "joint_paths.npz")
    man = manifest(
        pc.job,
        pc.mold,
        pc.motion,
        {"planning_s": {k: round(v, 3) for k, v in pc.times_s.items()}} | (extra or {}),
    )
    write_bundle(folder, man, pc.knots)

    def grasp_pictures() -> None:
        plot_grasp_strip(pc.mold, pc.problem, pc.grasp, folder / "grasp.png")
        plot_grasp_energy(pc.problem, pc.grasp, folder / "energy.png")
        plot_drape(pc.mold, pc.result, folder / "drape.png")

    def cell_pictures() -> None:
        plot_layout(pc.mold, pc.result, pc.cell, folder / "layout.png")
        plot_bundle(folder, man, pc.knots)

    _side_by_side(grasp_pictures, cell_pictures)
    return man


def _side_by_side(first, second) -> None:
    """Run ``first`` in a forked child and ``second`` here; raise if the child failed."""
    import multiprocessing as mp

    # A daemonic process (a worker of some engines) may not have children.
    if "fork" not in mp.get_all_start_methods() or mp.current_process().daemon:
        first()
        second()
        return
    child = mp.get_context("fork").Process(target=first, daemon=True)
    child.start()
    try:
        second()
    finally:
        child.join()
    if child.exitcode != 0:
        raise RuntimeError(f"writing the pictures failed in a child process ({child.exitcode})")


def plot_bundle(folder: Path, man: dict, knots: dict, dt_s: float = 5e-3) -> None:
    """``timeline.png`` and ``motion.png`` of a bundle, from its schedule and knots.

    Sampled every ``dt_s``: a picture to look at; ``layup verify`` checks every millisecond.
    """
    import numpy as np

    from plans.motion.knots import hermite
    from plans.motion.limits import MotionLimits
    from plans.motion.plots import plot_motion, plot_timeline

    plot_timeline(man["schedule"], man["cycle_time_s"], folder / "timeline.png")
    lim = MotionLimits.from_json(man["limits"])
    samples = {}
    t = np.arange(0.0, man["cycle_time_s"], dt_s)
    for name, kn in knots.items():
        _, qd, qdd, _ = hermite(*kn, t)
        samples[name] = {"t": t, "qd": qd, "qdd": qdd}
    samples["tcp"] = _roller_speed(man, knots["drape"], t)
    plot_motion(samples, lim, man["process"]["roller_speed_mps"], folder / "motion.png")


def _roller_speed(man: dict, knots, t):
    """The axle centre's speed (m/s) at times ``t`` while rolling, NaN elsewhere."""
    import numpy as np

    from plans.motion.knots import hermite
    from plans.robot.model import Iiwa14

    speed = np.full(len(t), np.nan)
    robot = Iiwa14()
    T_axle = np.array(man["roller"]["T_flange_axle"])
    for e in man["schedule"]:
        if e["robot"] != "drape" or e["action"] != "roll":
            continue
        sel = np.flatnonzero((t >= e["t0_s"]) & (t <= e["t1_s"]))
        if len(sel) < 2:
            continue
        q, _, _, _ = hermite(*knots, t[sel])
        p = robot.fk_batch(q, T_axle)[:, :3, 3]
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t[sel])
        speed[sel[1:]] = v
    return {"t": t, "speed_mps": speed}


def run(args: argparse.Namespace) -> int:
    """Plan the job and write its bundle."""
    for name in ("time_limit", "grasp_time_limit"):
        v = getattr(args, name)
        if not v > 0:
            raise LayupError(f"--{name.replace('_', '-')} must be positive, not {v:g}")
    if args.workers is not None and args.workers < 1:
        raise LayupError(f"--workers must be at least 1, not {args.workers}")
    job = job_from_args(args)
    out = Path(args.out) if args.out else Path("out") / job.name
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"plan: {msg}", file=sys.stderr)

    if job.is_laminate:
        return _run_laminate(args, job, out, say)
    if args.cluster or args.workers is not None:
        raise LayupError("--workers and --cluster plan the plies of a laminate job (one with "
                         "'plies'); this job has one ply")  # fmt: skip
    pc = plan_cell(job, args.time_limit, args.grasp_time_limit, args.seed, log=say)
    with staged_output(out) as tmp:
        man = write_plan(tmp, pc)
    total = time.perf_counter() - t0
    summary = {
        "out": str(out),
        "cycle_time_s": man["cycle_time_s"],
        "planning_s": man["planning_s"] | {"total_s": round(total, 3)},
        "strokes": sum(1 for e in man["schedule"] if e["action"] == "roll"),
        "actions": _action_totals(man["schedule"]),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        _print(summary)
    return 0


def _run_laminate(args: argparse.Namespace, job, out: Path, say) -> int:
    """Plan every ply of a laminate into ``out``: a bundle per ply and the manifest."""
    from cell.commands.laminate import default_workers, make_engine, plan_laminate

    workers = args.workers or default_workers(len(job.plies))
    t0 = time.perf_counter()
    with staged_output(out) as tmp, make_engine(args.cluster, workers) as engine:
        man = plan_laminate(job, tmp, engine, args.seed, args.time_limit, args.grasp_time_limit,
                            say)  # fmt: skip
    summary = {
        "out": str(out),
        "plies": len(man["plies"]),
        "cycle_time_s": man["cycle_time_s"],
        "planning": man["planning"]
        | {"total_s": round(time.perf_counter() - t0, 3)}
        | (
            {"cluster": engine.address, "cluster_start_s": round(engine.start_s, 3)}
            if args.cluster
            else {}
        ),
        "bundles": [p["bundle"] for p in man["plies"]],
    }
    if args.json:
        print(json.dumps(summary))
    else:
        p = summary["planning"]
        print(
            f"plan: {summary['plies']} plies, layup {summary['cycle_time_s'] / 60:.1f} min in "
            f"all; planned in {p['total_s']:.1f} s on {p['engine']} ({p['workers']} workers; "
            f"per ply {', '.join(f'{t:.0f}' for t in p['per_ply_s'])} s)\n"
            f"written: {out}/laminate.json and {', '.join(summary['bundles'])}"
        )
    return 0


def _action_totals(schedule: list[dict]) -> dict:
    out: dict = {}
    for e in schedule:
        d = out.setdefault(e["robot"], {})
        d[e["action"]] = round(d.get(e["action"], 0.0) + e["t1_s"] - e["t0_s"], 3)
    return out


def _print(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    c = s["cycle_time_s"]
    t = Table(title=f"plan: cycle time {c:.1f} s ({c / 60:.1f} min) per ply, "
                    f"{s['strokes']} strokes")  # fmt: skip
    actions = sorted({a for d in s["actions"].values() for a in d})
    t.add_column("robot")
    for a in actions:
        t.add_column(f"{a} s", justify="right")
    for robot, d in s["actions"].items():
        t.add_row(robot, *(f"{d.get(a, 0.0):.1f}" for a in actions))
    Console().print(t)
    p = s["planning_s"]
    print(
        "planning: "
        + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in p.items())
        + f"\nwritten: {s['out']}/plan.json, trajectories.npz, timeline.png, motion.png, "
        "placements.json, joint_paths.npz, grasp.json, drape.npz and pictures"
    )
