"""``layup drape``: the fully draped ply, its stages, partition, grasp points and drape paths."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from cell.commands._common import add_job_arguments, job_from_args, staged_output

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``drape`` subcommand."""
    p = sub.add_parser(
        "drape",
        help="drape a ply on a mold (kinematic drape + automatic expert input)",
        description="Drape the job's ply on its mold and write DIR/drape.npz and DIR/drape.png.",
    )
    add_job_arguments(p)
    p.add_argument("--out", metavar="DIR", help="output folder (default: out/<job name>)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Drape, write the files, print the metrics."""
    from plans.drape.result import drape_job
    from plans.plots import plot_drape

    job = job_from_args(args)
    out = Path(args.out) if args.out else Path("out") / job.name
    if job.is_laminate:
        return _drape_laminate(job, out, args.json)
    log.info("draping job %s", job.name)
    mold, result = drape_job(job)
    with staged_output(out) as tmp:
        result.save(tmp / "drape.npz")
        plot_drape(mold, result, tmp / "drape.png")
    metrics = result.metrics() | {"out": str(out), "files": ["drape.npz", "drape.png"]}
    if args.json:
        print(json.dumps(metrics))
    else:
        print_summary(metrics)
    return 0


def _drape_laminate(job, out: Path, as_json: bool) -> int:
    """Drape every ply of a laminate on its stack into ``out/ply-NN``."""
    from cell.commands.laminate import refuse_unplannable
    from plans.drape.result import drape_job
    from plans.laminate import check_ply_fits
    from plans.plots import plot_drape

    molds = [job.ply_job(k).mold.load() for k in range(len(job.plies))]
    for k, mold in enumerate(molds):
        check_ply_fits(job, k, mold)
    refuse_unplannable(job)
    metrics = []
    with staged_output(out) as tmp:
        for k, mold in enumerate(molds):
            _, result = drape_job(job.ply_job(k), mold=mold)
            sub = tmp / f"ply-{k + 1:02d}"
            sub.mkdir()
            result.save(sub / "drape.npz")
            plot_drape(mold, result, sub / "drape.png")
            metrics.append(result.metrics() | {"offset_mm": job.stack_offset_m(k) * 1e3,
                                               "out": str(out / sub.name)})  # fmt: skip
    if as_json:
        print(json.dumps({"plies": metrics}))
    else:
        for m in metrics:
            print_summary(m)
    return 0


def print_summary(m: dict) -> None:
    """Human-readable table of the drape metrics."""
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"drape of {m['job']} on mold {m['mold']}", show_header=False)
    t.add_row("nodes", f"{m['nodes']} ({m['rows']} x {m['cols']}, link {m['link_mm']:g} mm)")
    t.add_row("shear max / mean", f"{m['max_shear_deg']:.2f} / {m['mean_shear_deg']:.2f} deg")
    t.add_row(
        "cells past locking", f"{m['cells_over_locking']} (locking {m['locking_angle_deg']:g} deg)"
    )
    t.add_row("max surface gap", f"{m['max_surface_gap_mm']:.2e} mm")
    t.add_row("max link error", f"{m['max_link_error']:.2e}")
    t.add_row("stages", str(m["stages"]))
    t.add_row(
        "grasp points",
        f"{m['grasp_points']} (grasp1 {m['grasp_points_per_robot'][0]}, "
        f"grasp2 {m['grasp_points_per_robot'][1]})",
    )
    t.add_row("drape paths", f"{m['drape_paths']} ({m['waypoints']} waypoints)")
    t.add_row("generated", ", ".join(m["automatic"]) or "nothing (all from the job)")
    t.add_row("written", f"{m['out']}/drape.npz, {m['out']}/drape.png")
    Console().print(t)
