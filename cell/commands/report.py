"""``layup report RUN_DIR``: the run's report, one HTML page that opens offline, and its video.

Reads the run folder that ``layup run`` wrote; changes nothing in it but ``report.html`` and
``run.mp4``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from plans.errors import LayupError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``report`` subcommand."""
    p = sub.add_parser("report", help="write a run's HTML report (and its video)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the --out folder of a 'layup run'")
    p.add_argument("--out", metavar="FILE",
                   help="where the page goes (default RUN_DIR/report.html)")
    p.add_argument("--no-video", action="store_true",
                   help="do not encode run.mp4 (an existing one is still embedded)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Write the report of ``args.run_dir``."""
    from cell.commands._common import stage_progress
    from cell.report.build import build_report
    from cell.report.run_folder import read_run_folder

    folder = read_run_folder(args.run_dir)
    out = Path(args.out) if args.out else folder.path / "report.html"
    if out.is_dir():
        raise LayupError(f"--out '{out}' is a folder; give a file name")
    with stage_progress() as progress:
        page, facts = build_report(folder, video=not args.no_video,
                                   progress=lambda s, f: progress("report", f))  # fmt: skip
    try:
        out.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise LayupError(f"cannot write '{out}': {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps({"report": str(out), **facts}))
    else:
        t = facts["time_table_s"]
        video = facts.get("video")
        print(f"report: {out} ({len(page) / 1e6:.1f} MB)\n"
              f"ply in the cell {t['cell']:.1f} s: layup {t['layup']:.1f} s, waiting "
              f"{t['waiting']:.1f} s, intervention {t['intervention']:.1f} s; "
              f"{facts['interventions']} interventions; "
              + (f"video {video['path']} ({video['frames']} frames)" if video else "no video"))
        for n in facts["notes"]:
            print(f"note: {n}", file=sys.stderr)
    return 0
