"""``layup bench motion``: planning time per phase and cycle time per ply (paper Table 9).

The paper: planning 6.6 min per mold, layup 8.5 min per ply.

Per mold, in one run: drape, grasp plan, placement and motion planning times; the cycle time
with TOPP-RA strokes and Ruckig legs against the baseline of the same schedule at constant
roller speed with a trapezoid per segment (:mod:`plans.motion.baseline`); and the checks of
:mod:`plans.motion.verify` at 1 kHz, as ratios to the limits.
"""

from __future__ import annotations

import argparse
import json
import time

from plans.errors import LayupError

PAPER_PLANNING_S = 6.6 * 60.0
PAPER_LAYUP_S = 8.5 * 60.0
#: Tolerances of the issue's targets: speed +1 %, acceleration +5 %, jerk at its limit.
SPEED_TOL, ACC_TOL, JERK_TOL = 1.01, 1.05, 1.0 + 1e-6


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench motion``."""
    p = sub.add_parser(
        "motion", help="planning time per phase and cycle time per ply vs a baseline (Table 9)"
    )
    p.add_argument("--molds", default="A,B,C,D,E,F", help="comma-separated built-in molds")
    p.add_argument("--no-verify", action="store_true", help="skip the 1 kHz checks")
    p.add_argument("--json", action="store_true", help="print a JSON list of rows")
    p.set_defaults(func=run)


def bench_mold(name: str, verify: bool = True) -> dict:
    """One row: times, cycle time against the baseline, and the checks' figures."""
    from cell.commands.plan import plan_cell
    from plans.job import builtin_job
    from plans.motion.baseline import baseline_cycle_s
    from plans.motion.verify import check_plan

    job = builtin_job(name)
    t = time.perf_counter()
    try:
        pc = plan_cell(job)
    except LayupError as exc:
        return {"mold": name, "error": str(exc), "total_s": round(time.perf_counter() - t, 2)}
    total = time.perf_counter() - t
    plan = pc.motion
    base = baseline_cycle_s(plan)
    row = {
        "mold": name,
        **{k: round(v, 3) for k, v in pc.times_s.items()},
        "total_s": round(total, 3),
        "cycle_s": round(plan.cycle_time_s, 2),
        "baseline_cycle_s": round(base, 2),
        "cycle_ratio": round(plan.cycle_time_s / base, 4),
        "strokes": len(plan.strokes),
    }
    if verify:
        t = time.perf_counter()
        rep = check_plan(pc.knots, plan.schedule(), plan.T_mold_robot, plan.tools, plan.limits,
                         plan.speed_cap_mps, pc.mold, pc.result.paths)  # fmt: skip
        r = rep["robots"].values()
        roll = rep["rolling"]
        row |= {
            "verify_s": round(time.perf_counter() - t, 2),
            "max_speed_ratio": round(max(x["speed_ratio"] for x in r), 4),
            "max_acc_ratio": round(max(x["acc_ratio"] for x in r), 4),
            "max_jerk_ratio": round(max(x["jerk_ratio"] for x in r), 4),
            "min_range_margin_rad": min(x["range_margin_rad"] for x in r),
            "roll_speed_ratio": round(roll["speed_ratio"], 4),
            "axle_error_mm": round(roll["axle_error_m"] * 1e3, 3),
            "roller_depth_mm": round(roll["max_depth_m"] * 1e3, 3),
            "waypoint_miss_mm": round(roll["waypoint_miss_m"] * 1e3, 3),
            "arm_clearance_mm": round(rep["arm_clearance_m"] * 1e3, 1),
            "mold_clearance_mm": round(min(x["mold_clearance_m"] for x in r) * 1e3, 2),
        }
        row["targets_met"] = bool(
            row["max_speed_ratio"] <= SPEED_TOL and row["max_acc_ratio"] <= ACC_TOL
            and row["max_jerk_ratio"] <= JERK_TOL and row["min_range_margin_rad"] >= -1e-9
            and row["roll_speed_ratio"] <= SPEED_TOL and row["axle_error_mm"] <= 1.0
            and row["roller_depth_mm"] <= 1.0 and row["waypoint_miss_mm"] <= 2.0
            and row["arm_clearance_mm"] > 0.0 and row["mold_clearance_mm"] >= 0.0
            and row["motion_s"] <= 5.0 and row["cycle_ratio"] < 1.0
        )  # fmt: skip
    return row


def run(args: argparse.Namespace) -> int:
    """Plan every mold asked for and print the table."""
    from plans.mold import builtin_names

    names = [m.strip().upper() for m in args.molds.split(",") if m.strip()]
    known = builtin_names()
    bad = [m for m in names if m not in known]
    if bad or not names:
        raise LayupError(f"--molds: unknown mold(s) {bad or names}; built-in: {','.join(known)}")
    rows = [bench_mold(m, verify=not args.no_verify) for m in names]
    if args.json:
        print(json.dumps(rows))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title="bench motion: planning per phase (s), cycle per ply (s) vs baseline; "
                    f"paper Table 9: planning {PAPER_PLANNING_S:.0f} s, layup "
                    f"{PAPER_LAYUP_S:.0f} s per ply")  # fmt: skip
    cols = ("mold", "drape_s", "grasp_s", "placement_s", "motion_s", "total_s", "cycle_s",
            "baseline_cycle_s", "cycle_ratio", "max_speed_ratio", "max_acc_ratio",
            "max_jerk_ratio", "axle_error_mm", "roller_depth_mm", "waypoint_miss_mm",
            "arm_clearance_mm", "mold_clearance_mm", "targets_met")  # fmt: skip
    for c in cols:
        t.add_column(c.replace("_", " "))
    for r in rows:
        if "error" in r:
            t.add_row(r["mold"], *["-"] * (len(cols) - 2), "no")
            continue
        t.add_row(*(str(r.get(c, "-")) for c in cols))
    Console(width=250).print(t)
    for r in rows:
        if "error" in r:
            print(f"mold {r['mold']}: {r['error']}")
    return 0
