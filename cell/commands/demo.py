"""``layup demo``: the main job end to end on a built-in mold, with a report to look at.

The pipeline of ``layup plan`` (drape, grasp plan around the placed draping arm, placement of
the grasping robots, timed motions on one clock) into its bundle, and an HTML report.
"""

from __future__ import annotations

import argparse
import html
import json
import sys
from pathlib import Path

from cell.commands._common import staged_output
from plans.errors import LayupError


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
    """Plan the built-in job into a bundle and write its pictures and an HTML report."""
    from cell.commands.plan import plan_cell, write_plan
    from plans.job import builtin_job

    if not args.grasp_time_limit > 0:
        raise LayupError(f"--grasp-time-limit must be positive, not {args.grasp_time_limit:g}")
    job = builtin_job(args.mold)
    out = Path(args.out)

    def say(msg: str) -> None:
        print(f"demo: {msg} (mold {args.mold})", file=sys.stderr)

    pc = plan_cell(job, time_limit_s=60.0, grasp_time_limit_s=args.grasp_time_limit, log=say)
    with staged_output(out) as tmp:
        man = write_plan(tmp, pc)
        summary = {
            "mold": pc.mold.summary(),
            "drape": pc.result.metrics(),
            "grasp": pc.grasp.summary(pc.problem.partition),
            "placement": pc.cell.summary(),
            "motion": {
                "cycle_time_s": man["cycle_time_s"],
                "strokes": sum(1 for e in man["schedule"] if e["action"] == "roll"),
                **{f"planning {k[:-2]} s": v for k, v in man["planning_s"].items()},
            },
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        (tmp / "report.html").write_text(_report(summary))
    if args.json:
        print(json.dumps(summary | {"out": str(out)}))
    else:
        m, g = summary["drape"], summary["grasp"]
        c = man["cycle_time_s"]
        print(
            f"demo on mold {pc.mold.name}: {m['nodes']} nodes draped (shear max "
            f"{m['max_shear_deg']:.2f} deg), {m['stages']} stages, {m['grasp_points']} grasp "
            f"points, {m['drape_paths']} drape paths; grasp plan with "
            f"{sum(r['regrasps'] for r in g['robots'])} regrasps, "
            f"{g['colliding_particles']} particle contacts; robots placed "
            f"({', '.join(k for k, v in summary['placement']['robots'].items() if v['verified'])}"
            f" verified); motions timed: cycle {c:.0f} s ({c / 60:.1f} min) per ply\n"
            f"bundle: {out / 'plan.json'}\nreport: {out / 'report.html'}"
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
        f"<h2>Cell layout</h2>{_img('layout.png')}{placements}"
        f"<h2>Motion</h2><p>The three robots on one clock (layup plan's bundle: plan.json, "
        f"trajectories.npz).</p>{_table(summary['motion'])}"
        f"{_img('timeline.png')}{_img('motion.png')}"
        "</body></html>"
    )
