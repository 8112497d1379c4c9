"""``layup demo``: the main job end to end on a built-in mold, with a report to look at.

Today the pipeline is the drape (mold, kinematic drape, automatic expert input, drape paths);
each later planning stage adds its step and pictures here.
"""

from __future__ import annotations

import argparse
import html
import json
from pathlib import Path

from cell.commands._common import staged_output


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``demo`` subcommand."""
    p = sub.add_parser("demo", help="run the end-to-end demo on a built-in mold")
    p.add_argument("--mold", default="D", metavar="NAME", help="built-in mold (default: D)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output folder")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Plan the built-in job and write its pictures and an HTML report."""
    from plans.drape.result import drape_job
    from plans.job import builtin_job
    from plans.plots import plot_drape

    job = builtin_job(args.mold)
    mold, result = drape_job(job)
    summary = {"mold": mold.summary(), "drape": result.metrics()}
    out = Path(args.out)
    with staged_output(out) as tmp:
        result.save(tmp / "drape.npz")
        plot_drape(mold, result, tmp / "drape.png")
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        (tmp / "report.html").write_text(_report(summary, ["drape.png"]))
    if args.json:
        print(json.dumps(summary | {"out": str(out)}))
    else:
        m = summary["drape"]
        print(
            f"demo on mold {mold.name}: {m['nodes']} nodes draped (shear max "
            f"{m['max_shear_deg']:.2f} deg), {m['stages']} stages, {m['grasp_points']} grasp "
            f"points, {m['drape_paths']} drape paths\nreport: {out / 'report.html'}"
        )
    return 0


def _report(summary: dict, images: list[str]) -> str:
    rows = "".join(
        f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
        for k, v in summary["drape"].items()
    )
    imgs = "".join(f'<p><img src="{html.escape(i)}" style="max-width:100%"></p>' for i in images)
    name = html.escape(summary["mold"]["name"])
    return (
        "<!doctype html><html><head><meta charset='utf-8'>"
        f"<title>layup demo: mold {name}</title>"
        "<style>body{font-family:sans-serif;margin:2em}th{text-align:left;padding-right:1em}"
        "</style></head><body>"
        f"<h1>layup demo: mold {name}</h1>"
        f"<p>{html.escape(summary['mold']['description'])}</p>"
        f"<h2>Drape</h2>{imgs}<table>{rows}</table></body></html>"
    )
