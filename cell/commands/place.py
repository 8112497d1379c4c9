"""``layup place``: where the three robots stand around the mold (paper Sec. 7), with a picture.

Wires the job, the drape and the capability map into :func:`plans.placement.cell.place_cell`
and writes its files; the planning itself lives in ``plans.placement``.
"""

from __future__ import annotations

import argparse
import json
import sys

from cell.commands._common import add_job_arguments, job_from_args, staged_output
from plans.errors import LayupError
from plans.grasp import GRASP_TIME_LIMIT_S


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``place`` subcommand."""
    p = sub.add_parser(
        "place",
        help="place the draping and both grasping robots around the mold",
        description="Drape the job, then place the draping robot (every drape path verified by "
        "constrained IK) and both grasping robots (every grasp location verified), with base "
        "keep-outs and no arm-arm collision at any stage. Writes DIR/placements.json "
        "(T_mold_robot per robot), DIR/joint_paths.npz and DIR/layout.png; with "
        "--plan-grasps also the grasp plan made around the placed draping arm.",
    )
    add_job_arguments(p)
    p.add_argument(
        "--time-limit",
        type=float,
        default=30.0,
        metavar="S",
        help="time limit of each robot's anytime search, s (default 30)",
    )
    p.add_argument("--out", metavar="DIR", help="output folder (default: out/<job name>)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--grasp-plan",
        metavar="grasp.json",
        help="grasp locations from a plan written by 'layup grasp' (default: plan the grasps "
        "once the draping robot stands, --plan-grasps)",
    )
    p.add_argument(
        "--plan-grasps",
        action="store_true",
        help="plan the grasps once the draping robot stands, where the grippers clear its arm "
        "and each holds the ply on its side, and place the grasping robots for that plan; also "
        "writes grasp.json, grasp.png and energy.png (the default)",
    )
    p.add_argument(
        "--band",
        action="store_true",
        help="no grasp plan: place the grasping robots for every grasp point of their partition "
        "over the height band the grasp planner searches (faster; a ply split front/back, as "
        "on molds B and E, has no such cell)",
    )
    p.add_argument(
        "--grasp-time-limit",
        type=float,
        default=GRASP_TIME_LIMIT_S,
        metavar="S",
        help="when planning the grasps: time limit of each grasping robot's search, s (default 60)",
    )
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    p.set_defaults(func=run)


def _progress(stage: str, frac: float) -> None:
    print(f"\rcapability map (first use): {stage} {100 * frac:5.1f} %", end="", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Place the robots and write the placements, joint paths and layout picture."""
    from pathlib import Path

    if not args.time_limit > 0:
        raise LayupError(f"--time-limit must be positive, not {args.time_limit:g}")
    if args.grasp_plan is not None and not Path(args.grasp_plan).is_file():
        raise LayupError(f"--grasp-plan '{args.grasp_plan}' is not a file")
    if sum((args.grasp_plan is not None, args.plan_grasps, args.band)) > 1:
        raise LayupError("give one of --grasp-plan, --plan-grasps and --band, not more")
    plan_grasps = args.grasp_plan is None and not args.band
    if not args.grasp_time_limit > 0:
        raise LayupError(f"--grasp-time-limit must be positive, not {args.grasp_time_limit:g}")
    from cell.commands.grasp import write_outputs
    from plans.drape.result import drape_job
    from plans.grasp.plan import grasp_planner
    from plans.placement.cell import place_cell
    from plans.placement.output import plot_layout, save_joint_paths, save_placements
    from plans.placement.reach import check_mold_reach
    from plans.robot.capability import default_cache_path, load_or_build
    from plans.robot.model import Iiwa14

    job = job_from_args(args)
    mold, result = drape_job(job, reach_check=check_mold_reach)
    path = default_cache_path()
    cmap = load_or_build(path, Iiwa14(), progress=None if path.exists() else _progress)
    cell = place_cell(
        mold,
        result,
        cmap,
        time_limit_s=args.time_limit,
        seed=args.seed,
        speed_mps=job.process.roller_speed_mps,
        force_n=job.process.drape_force_n,
        grasp_plan=args.grasp_plan,
        grasp_planner=grasp_planner(
            result, mold.distance_field(), job.material, args.grasp_time_limit
        )
        if plan_grasps
        else None,
    )
    out = Path(args.out) if args.out else Path("out") / job.name
    with staged_output(out) as tmp:
        if cell.grasp is not None:
            problem, plan = cell.grasp
            write_outputs(tmp, mold, result, problem, plan)
        save_placements(cell, tmp / "placements.json")
        save_joint_paths(cell, tmp / "joint_paths.npz")
        plot_layout(mold, result, cell, tmp / "layout.png")
    summary = cell.summary() | {"out": str(out)}
    if cell.grasp is not None:
        summary["grasp"] = cell.grasp[1].summary(cell.grasp[0].partition)
    if args.json:
        print(json.dumps(summary))
    else:
        _print(summary)
    return 0


def _print(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"placement (draping robot: first verified after {s['time_to_first_s']} s)")
    for col in (
        "robot",
        "x m",
        "y m",
        "yaw deg",
        "z m",
        "waypoints",
        "verified",
        "min manip.",
        "max speed ratio",
        "max torque ratio",
        "samples",
    ):
        t.add_column(col)
    for name, r in s["robots"].items():
        t.add_row(
            name,
            f"{r['x_m']:.3f}",
            f"{r['y_m']:.3f}",
            f"{r['yaw_deg']:.1f}",
            f"{r['z_m']:.3f}",
            str(r["waypoints"]),
            "yes" if r["verified"] else "NO",
            f"{r['min_manipulability']:.3f}",
            f"{r['max_joint_speed_ratio']:.2f}",
            f"{r['max_torque_ratio']:.2f}",
            str(r["samples_tried"]),
        )
    Console().print(t)
    print(
        f"arm-arm clearance {1e3 * s['min_arm_clearance_m']:.0f} mm, bases at least "
        f"{s['min_base_distance_m']:.2f} m apart"
    )
    for failed in s.get("retries", []):
        print(f"placed again after: {failed}")
    if "grasp" in s:
        g = s["grasp"]
        print(
            f"grasp plan around the draping arm: {sum(r['regrasps'] for r in g['robots'])} "
            f"regrasps, {g['colliding_particles']} particle contacts; also written: "
            "grasp.json, grasp.png, energy.png, drape.npz, drape.png"
        )
    print(f"written: {s['out']}/placements.json, joint_paths.npz, layout.png")
