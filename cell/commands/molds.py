"""``layup molds``: list the built-in molds."""

from __future__ import annotations

import argparse
import json

from plans import builtin_molds
from plans.mold import builtin, builtin_names


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``molds`` subcommand."""
    p = sub.add_parser("molds", help="list the built-in molds")
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """List every built-in mold with its size and default job."""
    rows = []
    for name in builtin_names():
        info = builtin(name).summary()
        spec = builtin_molds.SPECS[name]
        info.update(
            link_mm=spec.link * 1e3,
            ply_mm=[
                round(spec.ply_links[0] * spec.link * 1e3, 1),
                round(spec.ply_links[1] * spec.link * 1e3, 1),
            ],
            stages=spec.stages,
        )
        rows.append(info)
    if args.json:
        print(json.dumps({"molds": rows}))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title="built-in molds (size in mm; default ply and stages)")
    for col in ("name", "size", "flange", "default ply", "link", "stages", "description"):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r["name"],
            f"{r['length_mm']:g} x {r['width_mm']:g} x {r['height_mm']:g}",
            f"{r['flange_mm']:g}",
            f"{r['ply_mm'][0]:g} x {r['ply_mm'][1]:g}",
            f"{r['link_mm']:g}",
            str(r["stages"]),
            r["description"],
        )
    Console().print(table)
    return 0
