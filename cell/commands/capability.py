"""``layup capability build``: make the iiwa's capability map (paper Sec. 7.3) and cache it.

The placement planner builds the same map on first use; this command does it ahead of time,
with progress on stderr, and says where the file went.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from plans.errors import LayupError


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``capability`` and its ``build`` action."""
    p = sub.add_parser("capability", help="the robot's capability map")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = actions.add_parser("build", help="build the capability map and cache it")
    b.add_argument(
        "--samples", type=float, default=1e7, help="random joint configurations (default 1e7)"
    )
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--out", metavar="PATH", help="where to write it (default: the cache)")
    b.add_argument("--force", action="store_true", help="rebuild even if the file exists")
    b.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    b.set_defaults(func=run_build)


def run_build(args: argparse.Namespace) -> int:
    """Build (or find) the map and report its size and build time."""
    from cell.commands._common import stage_progress
    from plans.robot.capability import CapabilityMap, build_capability_map, default_cache_path
    from plans.robot.model import Iiwa14

    if not 1e3 <= args.samples <= 1e9:
        raise LayupError(f"--samples must be between 1e3 and 1e9, not {args.samples:g}")
    path = Path(args.out) if args.out else default_cache_path()
    if path.suffix != ".npz":
        raise LayupError(f"--out '{path}' must end in .npz")
    t0 = time.perf_counter()
    built = False
    if path.exists() and not args.force:
        cmap = CapabilityMap.load(path)
    else:
        with stage_progress() as report:
            cmap = build_capability_map(
                Iiwa14(), n_samples=int(args.samples), seed=args.seed, progress=report
            )
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp.npz")
            cmap.save(tmp)
            tmp.replace(path)  # never a truncated map where the planner looks for one
        except OSError as exc:
            raise LayupError(f"cannot write the map to '{path}': {exc.strerror or exc}") from None
        built = True
    out = {
        "path": str(path),
        "built": built,
        "time_s": round(time.perf_counter() - t0, 2),
        "size_mb": round(path.stat().st_size / 1e6, 3),
        "reachable_voxels": int(cmap.reachable.sum()),
    }
    if args.json:
        print(json.dumps(out))
    else:
        what = "built" if built else "already there (use --force to rebuild)"
        print(
            f"capability map {what}: {out['path']} ({out['size_mb']} MB, "
            f"{out['reachable_voxels']} reachable voxels, {out['time_s']} s)"
        )
    return 0
