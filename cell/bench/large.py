"""``layup bench large``: planning cost on a large mold, and how fast an unreachable one is refused.

Drapes a ply on a generated dome, generates its tool paths and its distance field, and times
the early reach check on a dome no robot reaches; the voxel distance transform is the
baseline, timed beside the height field's own distance on a mold where it is affordable.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from plans.errors import InfeasibleError, LayupError

TARGETS = {"large_s": 60.0, "refuse_s": 10.0}


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench large``."""
    p = sub.add_parser("large", help="large mold: drape, paths and distance field; refusal time")
    p.add_argument("--size", type=float, default=2.5, help="dome side, m (default 2.5)")
    p.add_argument("--ply", type=float, default=2.0, help="square ply side, m (default 2.0)")
    p.add_argument("--link", type=float, default=20.0, help="ply link, mm (default 20)")
    p.add_argument(
        "--unreachable-size", type=float, default=3.7, help="unreachable dome side, m (3.7)"
    )
    p.add_argument(
        "--unreachable-ply", type=float, default=3.4, help="its ply side, m (default 3.4)"
    )
    p.add_argument(
        "--baseline-size",
        type=float,
        default=1.0,
        help="dome side on which both distance fields are timed, m (default 1.0)",
    )
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=run)


def dome(side_m: float, height_m: float, flange_m: float = 0.05, base_m: float = 0.02):
    """A square plate of side ``side_m`` with a raised-cosine dome of ``height_m`` on it."""
    from plans.mold import Mold
    from plans.surface import AnalyticHeightField, Rect, Surface

    a = side_m / 2 - flange_m
    rise = height_m - base_m

    def fn(x, y):
        r = np.hypot(x, y)
        t = np.clip(r / a, 0.0, 1.0)
        g = 0.5 * (1.0 + np.cos(np.pi * t))
        dg = np.where(r < a, -0.5 * np.pi * np.sin(np.pi * t), 0.0)
        rs = np.where(r > 1e-12, r, 1.0)
        return base_m + rise * g, rise * dg / a * x / rs, rise * dg / a * y / rs

    solid = AnalyticHeightField(fn)
    h, f = side_m / 2, flange_m
    return Mold(
        name=f"dome-{side_m:g}m",
        description=f"generated: {side_m:g} m dome, {height_m * 1e3:.0f} mm high",
        solid=solid,
        surface=Surface(solid, Rect(-h + f, h - f, -h + f, h - f)),
        footprint=Rect(-h, h, -h, h),
        height_m=height_m,
        flange_m=flange_m,
        source="generated",
    )


def _job(ply_m: float, link_m: float):
    from plans.job import Job, MoldSpec, PlySpec

    n = max(2, round(ply_m / link_m))
    side = n * link_m
    return Job("large", MoldSpec(builtin="A"), PlySpec(side, side, link_m))


def measure(size_m, ply_m, link_m, unreachable_m, unreachable_ply_m, baseline_m) -> dict:
    """Time drape + paths + field on a dome, the refusal of an unreachable one, the baseline."""
    from plans.drape.result import drape_job
    from plans.placement.reach import check_mold_reach

    sizes = {"--size": size_m, "--ply": ply_m, "--link": link_m * 1e3,
             "--unreachable-size": unreachable_m, "--unreachable-ply": unreachable_ply_m,
             "--baseline-size": baseline_m}  # fmt: skip
    for name, v in sizes.items():
        if not v > 0:
            raise LayupError(f"{name} must be positive, not {v:g}")
    if ply_m >= size_m - 0.1 or unreachable_ply_m >= unreachable_m - 0.1:
        raise LayupError("a ply must be at least 0.1 m smaller than its mold (the flange)")
    height = lambda s: 0.1 * s  # noqa: E731 - domes as tall as a tenth of their side
    mold = dome(size_m, height(size_m))
    t0 = time.perf_counter()
    mold, result = drape_job(_job(ply_m, link_m), mold=mold)
    t1 = time.perf_counter()
    field = mold.distance_field()
    t2 = time.perf_counter()
    out = {
        "size_m": size_m,
        "ply_m": ply_m,
        "link_mm": link_m * 1e3,
        "nodes": int(result.drape.nodes.shape[0] * result.drape.nodes.shape[1]),
        "paths": len(result.paths),
        "waypoints": int(sum(len(p.positions) for p in result.paths)),
        "drape_paths_s": t1 - t0,
        "field_s": t2 - t1,
        "field_voxels": int(np.prod(field.shape)),
        "large_s": t2 - t0,
    }
    # The refusal: an unreachable dome and ply, with the check where planning starts.
    far = dome(unreachable_m, height(unreachable_m))
    t0 = time.perf_counter()
    try:
        drape_job(_job(unreachable_ply_m, link_m), mold=far, reach_check=check_mold_reach)
        reason = None
    except InfeasibleError as exc:
        reason = str(exc)
    out |= {"unreachable_m": unreachable_m, "refuse_s": time.perf_counter() - t0,
            "refused": reason is not None, "reason": reason}  # fmt: skip
    # Baseline: the voxel transform beside the height field's distance where it is affordable.
    small = dome(baseline_m, height(baseline_m))
    t0 = time.perf_counter()
    dense = small.distance_field(method="voxels")
    t1 = time.perf_counter()
    hf = small.distance_field(method="height_field")
    t2 = time.perf_counter()
    per_voxel = (t1 - t0) / np.prod(dense.shape)
    out |= {
        "baseline_m": baseline_m,
        "baseline_voxels": int(np.prod(dense.shape)),
        "baseline_voxels_s": t1 - t0,
        "baseline_height_field_s": t2 - t1,
        "baseline_max_diff_mm": float(np.abs(dense.sdf - hf.sdf).max() * 1e3),
        # What the voxel transform would take on the large mold, at its per-voxel rate.
        "voxels_estimate_s": float(per_voxel * out["field_voxels"]),
        "targets": TARGETS,
    }
    return out


def run(args: argparse.Namespace) -> int:
    """Print the large-mold figures as a table or JSON."""
    out = measure(args.size, args.ply, args.link * 1e-3, args.unreachable_size,
                  args.unreachable_ply, args.baseline_size)  # fmt: skip
    if args.json:
        print(json.dumps(out))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = TARGETS
    table = Table(title=f"large mold: {out['size_m']:g} m dome, {out['ply_m']:g} m ply")
    for col in ("figure", "ours", "baseline", "target"):
        table.add_column(col, justify="left" if col == "figure" else "right")
    rows = [
        ("nodes / paths / waypoints", f"{out['nodes']} / {out['paths']} / {out['waypoints']}",
         "", ""),
        ("drape + paths s", f"{out['drape_paths_s']:.1f}", "", ""),
        (f"distance field s ({out['field_voxels'] / 1e6:.0f} M voxels)", f"{out['field_s']:.1f}",
         f"~{out['voxels_estimate_s']:.0f} (voxel transform, est.)", ""),
        ("drape + paths + field s", f"{out['large_s']:.1f}", "", f"<= {t['large_s']:g}"),
        (f"refuse {out['unreachable_m']:g} m dome s", f"{out['refuse_s']:.1f}",
         "", f"<= {t['refuse_s']:g}"),
        (f"field on {out['baseline_m']:g} m dome s "
         f"({out['baseline_voxels'] / 1e6:.1f} M voxels)",
         f"{out['baseline_height_field_s']:.1f}", f"{out['baseline_voxels_s']:.1f} (voxels)", ""),
        ("  largest difference mm", f"{out['baseline_max_diff_mm']:.2f}", "", ""),
    ]  # fmt: skip
    for r in rows:
        table.add_row(*r)
    Console().print(table)
    print(f"refusal: {out['reason']}" if out["refused"] else "NOT REFUSED")
    return 0
