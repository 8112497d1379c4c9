"""``layup bench laminate``: a laminate on mold D planned with 1 and with 2 workers.

Plans an N-ply 0/45/-45/90 laminate on mold D ply by ply, once on one worker (the baseline)
and once on a pool of two (or on a Dask cluster), and reports the wall time, each ply's
time, the speed-up and whether the bundles are the same.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from plans.errors import LayupError

#: The issue's target: a 15-ply laminate planned whole in 8 minutes on the planning PC.
TARGET_S = 8 * 60.0
ANGLES_DEG = (0, 45, -45, 90)
#: Square plies of mold D, by fibre angle: its 240 mm ply, and the largest that fits the
#: drapable area turned by 45 degrees (a 240 mm square does not: its corners land off it).
SIDE_MM = {0: 240, 90: 240, 45: 180, -45: 180}


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench laminate``."""
    p = sub.add_parser("laminate", help="a 0/45/-45/90 laminate on mold D: 1 vs 2 workers")
    p.add_argument("--plies", type=int, default=15, help="plies in the laminate (default 15)")
    p.add_argument(
        "--cluster",
        metavar="ADDRESS|auto",
        help="plan the parallel run on a Dask cluster instead of the process pool",
    )
    p.add_argument("--workers", type=int, default=2, help="workers of the parallel run (2)")
    p.add_argument(
        "--time-limit", type=float, default=30.0, help="placement time limit per robot, s (30)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=run)


def laminate_yaml(n_plies: int) -> str:
    """The bench's job: ``n_plies`` plies on mold D, fibre angles 0/45/-45/90 repeating."""
    lines = ["name: bench-laminate", "mold: {builtin: D}", "ply: {link_mm: 15}", "plies:"]
    for k in range(n_plies):
        a = ANGLES_DEG[k % len(ANGLES_DEG)]
        side = SIDE_MM[a]
        lines.append(f"  - {{fiber_angle_deg: {a}, width_mm: {side}, length_mm: {side}}}")
    return "\n".join(lines) + "\n"


def _content(folder: Path) -> dict:
    """A bundle's plans and trajectories: what must not depend on the engine."""
    import numpy as np

    out = {}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        man = json.loads((sub / "plan.json").read_text())
        man.pop("planning_s", None)
        out[sub.name] = man
        with np.load(sub / "trajectories.npz") as z:
            out[sub.name + "/knots"] = {k: z[k].tobytes() for k in z.files}
    return out


def measure(n_plies: int, workers: int, cluster: str | None, time_limit_s: float,
            seed: int) -> dict:  # fmt: skip
    """Plan the laminate on one worker and on ``workers`` (or the cluster); time both."""
    from cell.commands.laminate import LocalEngine, make_engine, plan_laminate
    from plans.job import load_job

    if n_plies < 1:
        raise LayupError(f"--plies must be at least 1, not {n_plies}")
    if workers < 2:
        raise LayupError(f"--workers must be at least 2 (1 is the baseline), not {workers}")
    root = Path(tempfile.mkdtemp(prefix="layup-bench-laminate-"))
    try:
        job_file = root / "laminate.yaml"
        job_file.write_text(laminate_yaml(n_plies))
        job = load_job(job_file)
        runs = {}
        engines = {"1 worker": lambda: LocalEngine(1),
                   f"{workers} workers": lambda: make_engine(cluster, workers)}  # fmt: skip
        for label, make in engines.items():
            out = root / label.replace(" ", "-")
            out.mkdir()
            t0 = time.perf_counter()
            with make() as engine:
                started = time.perf_counter() - t0
                man = plan_laminate(job, out, engine, seed, time_limit_s)
            runs[label] = {
                "engine": engine.name,
                "workers": engine.workers,
                "wall_s": time.perf_counter() - t0,
                "start_s": started,
                "per_ply_s": man["planning"]["per_ply_s"],
                "cycle_time_s": man["cycle_time_s"],
            }
        one, many = runs.values()
        same = _content(root / "1-worker") == _content(root / f"{workers}-workers")
        return {
            "plies": n_plies,
            "angles_deg": [ANGLES_DEG[k % 4] for k in range(n_plies)],
            "runs": runs,
            "speed_up": one["wall_s"] / many["wall_s"],
            "same_bundle": same,
            "target_s": TARGET_S * n_plies / 15,
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)


def run(args: argparse.Namespace) -> int:
    """Print the laminate figures as a table or JSON."""
    out = measure(args.plies, args.workers, args.cluster, args.time_limit, args.seed)
    if args.json:
        print(json.dumps(out))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"laminate: {out['plies']} plies on mold D (0/45/-45/90)")
    for col in ("run", "engine", "wall s", "per ply s (mean / max)", "start s", "speed-up"):
        table.add_column(col, justify="left" if col in ("run", "engine") else "right")
    base = None
    for label, r in out["runs"].items():
        per = r["per_ply_s"]
        base = base or r["wall_s"]
        table.add_row(label, r["engine"], f"{r['wall_s']:.1f}",
                      f"{sum(per) / len(per):.1f} / {max(per):.1f}", f"{r['start_s']:.1f}",
                      f"{base / r['wall_s']:.2f}x")  # fmt: skip
    Console().print(table)
    print(f"target: {out['target_s']:.0f} s for {out['plies']} plies (8 min for 15); "
          f"same bundle on both: {'yes' if out['same_bundle'] else 'NO'}")  # fmt: skip
    return 0
