"""``layup demo``: the main job end to end on a built-in mold, with a report to look at.

Today the pipeline is the drape (mold, kinematic drape, automatic expert input, drape paths),
the placement of the draping robot, the grasp plan around its arm and the placement of both
grasping robots for that plan; each later stage adds its step here.
"""

from __future__ import annotations

import argparse
import html
import json
import sys
from pathlib import Path

from cell.commands._common import staged_output
from cell.commands.grasp import write_outputs
from plans.errors import InfeasibleError, LayupError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``demo`` subcommand."""
    p = sub.add_parser("demo", help="run the end-to-end demo on a built-in mold")
    p.add_argument("--mold", default="D", metavar="NAME", help="built-in mold (default: D)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output folder")
    p.add_argument(
        "--grasp-time-limit",
        type=float,
        default=20.0,
        metavar="S",
        help="time limit of each grasping robot's search, s (default 20)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Plan the built-in job and write its pictures and an HTML report."""
    from plans.drape.result import drape_job
    from plans.grasp.plan import grasp_planner, plan_grasps
    from plans.grasp.problem import GraspProblem
    from plans.job import builtin_job
    from plans.placement.cell import place_cell
    from plans.placement.output import plot_layout, save_joint_paths, save_placements
    from plans.robot.capability import default_cache_path, load_or_build
    from plans.robot.model import Iiwa14

    if not args.grasp_time_limit > 0:
        raise LayupError(f"--grasp-time-limit must be positive, not {args.grasp_time_limit:g}")
    job = builtin_job(args.mold)
    print(f"demo: draping mold {args.mold}", file=sys.stderr)
    mold, result = drape_job(job)
    field = mold.distance_field()
    out = Path(args.out)
    with staged_output(out) as tmp:
        print(
            "demo: placing the draping robot, planning the grasps around its arm, placing the "
            "grasping robots (capability map: built on first use, then cached)",
            file=sys.stderr,
        )
        cmap = load_or_build(default_cache_path(), Iiwa14())
        place_args = dict(
            time_limit_s=60.0,
            seed=0,
            speed_mps=job.process.roller_speed_mps,
            force_n=job.process.drape_force_n,
        )
        placement_note = (
            "grasps planned around the placed draping arm; grasping robots verified at the "
            "planned grasp locations"
        )
        try:
            planner = grasp_planner(result, field, job.material, args.grasp_time_limit)
            cell = place_cell(mold, result, cmap, grasp_planner=planner, **place_args)
            problem, plan = cell.grasp
        except InfeasibleError as exc:
            # Say so, and still show a grasp plan and a cell that reaches the grasp points'
            # whole height band.
            placement_note = f"no cell for grasps planned around the draping arm: {exc}"
            print(
                f"demo: {placement_note}; planning the grasps alone and placing for the grasp "
                "points' height band",
                file=sys.stderr,
            )
            problem = GraspProblem(result, field, job.material)
            plan = plan_grasps(problem, args.grasp_time_limit)
            cell = place_cell(mold, result, cmap, **place_args)
        write_outputs(tmp, mold, result, problem, plan)
        save_placements(cell, tmp / "placements.json")
        save_joint_paths(cell, tmp / "joint_paths.npz")
        plot_layout(mold, result, cell, tmp / "layout.png")
        summary = {
            "mold": mold.summary(),
            "drape": result.metrics(),
            "grasp": plan.summary(problem.partition),
            "placement": cell.summary() | {"note": placement_note},
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        (tmp / "report.html").write_text(_report(summary))
    if args.json:
        print(json.dumps(summary | {"out": str(out)}))
    else:
        m, g = summary["drape"], summary["grasp"]
        print(
            f"demo on mold {mold.name}: {m['nodes']} nodes draped (shear max "
            f"{m['max_shear_deg']:.2f} deg), {m['stages']} stages, {m['grasp_points']} grasp "
            f"points, {m['drape_paths']} drape paths; grasp plan with "
            f"{sum(r['regrasps'] for r in g['robots'])} regrasps, "
            f"{g['colliding_particles']} particle contacts; robots placed "
            f"({', '.join(k for k, v in summary['placement']['robots'].items() if v['verified'])}"
            f" verified)\nreport: {out / 'report.html'}"
        )
    return 0


def _table(d: dict) -> str:
    return (
        "<table>"
        + "".join(
            f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
            for k, v in d.items()
        )
        + "</table>"
    )


def _img(name: str) -> str:
    return f'<p><img src="{html.escape(name)}" style="max-width:100%"></p>'


def _report(summary: dict) -> str:
    name = html.escape(summary["mold"]["name"])
    g = summary["grasp"]
    robots = "".join(f"<h3>{html.escape(r['name'])}</h3>{_table(r)}" for r in g["robots"])
    problems = "".join(f"<li>{html.escape(p)}</li>" for p in g["problems"]) or "<li>none</li>"
    placements = "".join(
        f"<h3>{html.escape(name)}</h3>{_table(r)}"
        for name, r in summary["placement"]["robots"].items()
    )
    return (
        "<!doctype html><html><head><meta charset='utf-8'>"
        f"<title>layup demo: mold {name}</title>"
        "<style>body{font-family:sans-serif;margin:2em}th{text-align:left;padding-right:1em}"
        "</style></head><body>"
        f"<h1>layup demo: mold {name}</h1>"
        f"<p>{html.escape(summary['mold']['description'])}</p>"
        f"<h2>Drape</h2>{_img('drape.png')}{_table(summary['drape'])}"
        f"<h2>Grasp plan</h2>{_img('grasp.png')}{_img('energy.png')}"
        f"<p>Stages where the ply still touches the mold:</p><ul>{problems}</ul>{robots}"
        f"<h2>Cell layout</h2>{_img('layout.png')}"
        f"<p>{html.escape(summary['placement']['note'])}</p>{placements}"
        "</body></html>"
    )
