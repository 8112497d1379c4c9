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
from cell.report.html import img as _img
from cell.report.html import table as _table
from plans.errors import LayupError
from plans.grasp import GRASP_TIME_LIMIT_S


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``demo`` subcommand."""
    p = sub.add_parser("demo", help="run the end-to-end demo on a built-in mold")
    p.add_argument("--mold", default="D", metavar="NAME", help="built-in mold (default: D)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output folder")
    p.add_argument(
        "--grasp-time-limit",
        type=float,
        default=GRASP_TIME_LIMIT_S,
        metavar="S",
        help="time limit of each grasping robot's search, s (default 60)",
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
    say("running the plan on the emulated cell (layup run)")
    run = _run_plan(out)
    summary["run"] = run
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "report.html").write_text(_report(summary))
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
            f"{_registration_line(run.get('registration'))}"
            f"run on the emulated cell: {run['state']}, {run['steps']}/{run['steps_total']} "
            f"steps, roller {run['mean_roller_force_n']} N (std {run['force_std_n']} N), "
            f"{len(run['interventions'])} interventions, {run['realtime_factor']}x real time\n"
            f"bundle: {out / 'plan.json'}\nrun: {out / 'run'}\nreport: {out / 'report.html'}, "
            f"the run's: {out / 'run' / 'report.html'}"
        )
    return 0


def _registration_line(reg: dict | None) -> str:
    if not reg:
        return ""
    e, c = reg["estimated"], reg["camera_only"]
    return (f"setup phase: mold found at ({e['x_mm']:.2f}, {e['y_mm']:.2f}) mm, "
            f"{e['yaw_deg']:.3f} deg (camera alone: ({c['x_mm']:.2f}, {c['y_mm']:.2f}) mm, "
            f"{c['yaw_deg']:.3f} deg), {reg['touch_points']} touches, "
            f"{'re-planned' if reg['replanned'] else 'plan kept'} in {reg['time_s']:.1f} s\n")


#: Where the demo's mold really stands: off its planned place by this (the mold misplacement).
DEMO_MISPLACEMENT = "mold_misplacement:dx_mm=-10,dy_mm=6,dyaw_deg=-1.5"
#: A wrinkle ahead of the roller in stage 2's second stroke: the camera sees it at the stage's
#: end and the cell calls for help (the emulated operator presses it down and acknowledges).
DEMO_WRINKLE = "wrinkle@2:stroke=2,height_mm=8"


def _run_plan(out: Path) -> dict:
    """Run the bundle in ``out`` on the emulated cell of ``configs/sim.yaml``; its summary."""
    import shutil
    import time

    from cell.commands.runner import RunSetup, execute

    config = Path(__file__).resolve().parents[2] / "configs" / "sim.yaml"
    run_dir = out / "run"
    shutil.rmtree(run_dir, ignore_errors=True)
    # The mold stands off where the plan put it, as on a real cell: the run's setup phase
    # registers it (camera, then touch) and re-plans for it before the ply is loaded.
    setup = RunSetup.new(config, out, run_dir, in_process=True, emulated_operator=True,
                         faults=f"{DEMO_MISPLACEMENT};{DEMO_WRINKLE}", video=True)  # fmt: skip
    t = time.perf_counter()
    s = execute(setup)
    wall = time.perf_counter() - t
    s["wall_s"] = round(wall, 2)
    setup_s = (s.get("registration") or {}).get("time_s", 0.0) or 0.0
    s["realtime_factor"] = round((s["cycle_time_s"] or 0.0) / (wall - setup_s), 2)
    (run_dir / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    _force_plot(s, out / "run_force.png")
    # The run's own report (layup report): time table, registration, interventions, video.
    from cell.report.build import build_report
    from cell.report.run_folder import read_run_folder

    page, _ = build_report(read_run_folder(run_dir), video=True)
    (run_dir / "report.html").write_text(page, encoding="utf-8")
    return s


def _force_plot(s: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    strokes = s.get("strokes", {})
    if not strokes:
        return
    names = list(strokes)
    mean = [strokes[k]["mean_n"] for k in names]
    std = [strokes[k]["std_n"] for k in names]
    lo = [strokes[k]["min_n"] for k in names]
    hi = [strokes[k]["max_n"] for k in names]
    x = range(len(names))
    fig, ax = plt.subplots(figsize=(10, 3.5))
    ax.fill_between(x, lo, hi, color="0.85", label="min to max")
    ax.errorbar(x, mean, yerr=std, fmt=".", ms=3, lw=0.8, label="mean +- std")
    ax.axhline(s.get("commanded_force_n", 20.0), color="k", lw=0.8, ls="--", label="commanded")
    ax.set_xlabel("stroke, in the order rolled")
    ax.set_ylabel("roller force (N)")
    ax.set_title(f"roller force per stroke: {s['state']}, {len(s['interventions'])} interventions")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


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
        f"{_run_section(summary.get('run'))}"
        "</body></html>"
    )


def _run_section(run: dict | None) -> str:
    if not run:
        return ""
    keys = ("state", "stages_done", "steps", "steps_total", "cycle_time_s",
            "planned_cycle_time_s", "wall_s", "realtime_factor", "mean_roller_force_n",
            "force_std_n", "worst_stroke_force_std_n", "repairs", "camera_frames")  # fmt: skip
    ivs = "".join(
        f"<li>{html.escape(iv['step'])} ({html.escape(iv['kind'])}): "
        f"{html.escape(iv['message'])}</li>"
        for iv in run["interventions"]
    ) or "<li>none</li>"
    return (
        "<h2>Run on the emulated cell</h2><p>layup run on this bundle, through the HAL, with "
        "an emulated operator answering the cell's calls (run/journal.jsonl, "
        f"run/summary.json).</p>{_registration_section(run.get('registration'))}"
        f"{_table({k: run.get(k) for k in keys})}"
        f"{_img('run_force.png')}<p>Interventions:</p><ul>{ivs}</ul>"
    )


def _registration_section(reg: dict | None) -> str:
    if not reg:
        return ""
    rows = "".join(
        f"<tr><td>{name}</td>" + "".join(f"<td>{reg[key][k]:.3f}</td>" for k in
                                         ("x_mm", "y_mm", "z_mm", "yaw_deg")) + "</tr>"
        for name, key in (("camera only", "camera_only"), ("camera + touch", "estimated"))
    )  # fmt: skip
    return (
        f"<h3>Setup phase</h3><p>The emulated mold stood off its planned place "
        f"({html.escape(DEMO_MISPLACEMENT.split(':', 1)[1])}). The run registered it by depth "
        f"camera and {reg['touch_points']} touches of the roller, then "
        f"{'re-planned the bundle for it (run/plan)' if reg['replanned'] else 'kept the plan'}"
        f", in {reg['time_s']:.1f} s.</p><table><tr><th></th><th>x mm</th><th>y mm</th>"
        f"<th>z mm</th><th>yaw deg</th></tr>{rows}</table>"
    )
