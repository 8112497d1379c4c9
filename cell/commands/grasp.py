"""``layup grasp``: the grasp plan (Sec. 6) for a job, with its pictures."""

from __future__ import annotations

import argparse
import json

from cell.commands._common import add_job_arguments, job_from_args, staged_output
from plans.errors import LayupError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``grasp`` subcommand."""
    p = sub.add_parser(
        "grasp",
        help="plan where the grasping robots hold the ply at every stage",
        description="Drape the job, plan both grasping robots (Algorithm 1), combine them on "
        "the shared ply and write DIR/grasp.json, DIR/grasp.png and DIR/energy.png.",
    )
    add_job_arguments(p)
    p.add_argument("--out", metavar="DIR", help="output folder (default: out/<job name>)")
    p.add_argument(
        "--time-limit",
        type=float,
        default=60.0,
        metavar="S",
        help="time limit of each robot's anytime search, s (default 60)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="simulation processes (default: one per core, at most 2)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Plan the grasps, write the plan and its pictures."""
    from pathlib import Path

    if not args.time_limit > 0:
        raise LayupError(f"--time-limit must be positive, not {args.time_limit:g}")
    if args.workers is not None and args.workers < 1:
        raise LayupError(f"--workers must be at least 1, not {args.workers}")
    job = job_from_args(args)
    mold, result, problem, plan = plan_job(job, args.time_limit, args.workers)
    out = Path(args.out) if args.out else Path("out") / job.name
    with staged_output(out) as tmp:
        write_outputs(tmp, mold, result, problem, plan)
    summary = plan.summary(problem.partition) | {"out": str(out)}
    if args.json:
        print(json.dumps(summary))
    else:
        _print(summary)
    return 0


def plan_job(job, time_limit_s: float, workers: int | None = None):
    """Drape a job and plan its grasps: ``(mold, drape result, problem, plan)``."""
    from plans.drape.result import drape_job
    from plans.grasp.plan import plan_grasps
    from plans.grasp.problem import GraspProblem

    mold, result = drape_job(job)
    problem = GraspProblem(result, mold.distance_field(), job.material)
    return mold, result, problem, plan_grasps(problem, time_limit_s, workers)


def write_outputs(folder, mold, result, problem, plan) -> None:
    """Write drape.npz, drape.png, grasp.json, grasp.png and energy.png into ``folder``."""
    from plans.plots import plot_drape, plot_grasp_energy, plot_grasp_strip

    result.save(folder / "drape.npz")
    plot_drape(mold, result, folder / "drape.png")
    plan.save(folder / "grasp.json", problem)
    plot_grasp_strip(mold, problem, plan, folder / "grasp.png")
    plot_grasp_energy(problem, plan, folder / "energy.png")


def _print(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"grasp plan ({s['stages']} stages, {s['time_s']:.1f} s)")
    for col in (
        "robot",
        "nodes evaluated",
        "initial cost",
        "cost",
        "regrasps",
        "repositions",
        "touching",
        "stop",
    ):
        t.add_column(col)
    for r in s["robots"]:
        t.add_row(
            r["name"],
            f"{r['nodes_evaluated']} / {r['nodes_total']}",
            f"{r['initial_cost']:.4f}",
            f"{r['cost']:.4f}",
            str(r["regrasps"]),
            str(r["repositions"]),
            str(r["colliding_particles"]),
            r["stop_reason"],
        )
    Console().print(t)
    for p in s["problems"]:
        print(f"warning: {p}")
    print(f"written: {s['out']}/grasp.json, grasp.png, energy.png")
