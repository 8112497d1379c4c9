"""``layup bench placement``: the paper's Tables 5-7 re-measured beside the published figures.

Baselines 1 and 2 against ours (successful samples, time per sample, time to one solution),
the three constraint sequences, and the time to the first verified draping-robot placement.
Measures only; it writes no files.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

from plans.errors import LayupError

# Tables 5-7 of the paper, typed from it (seconds; successes out of 50 samples).
PAPER_T5 = {  # points, B1 successes, B1 s/sample, B1 s/solution, B2 succ., B2 s, B2 sd, B2 s/sol
    "A": (524, 1, 2.45, 122.43, 20, 1371.62, 1329.71, 3429.05),
    "B": (486, 4, 1.95, 24.43, 5, 3237.86, 1775.43, 32378.60),
    "C": (470, 1, 1.42, 71.14, 40, 364.67, 738.13, 455.83),
    "D": (479, 3, 2.72, 45.38, 18, 1309.60, 924.29, 3637.78),
    "E": (357, 7, 1.86, 13.29, 40, 62.62, 97.70, 78.28),
    "F": (413, 3, 0.93, 15.43, 15, 1696.22, 1983.71, 5654.06),
}
PAPER_T6 = {  # points, L1 gen s, L1 maximise s, L2 s, successes, s/solution, % vs B1, % vs B2
    "A": (524, 0.58, 1.81, 1.41, 11, 17.26, 85.90, 99.50),
    "B": (486, 0.06, 1.72, 2.29, 31, 6.57, 73.12, 99.98),
    "C": (470, 2.24, 2.51, 4.20, 32, 14.00, 80.33, 96.93),
    "D": (479, 0.05, 1.08, 4.11, 38, 6.90, 84.79, 99.81),
    "E": (357, 0.69, 0.59, 1.81, 50, 3.09, 76.75, 96.05),
    "F": (413, 0.31, 0.85, 0.59, 35, 2.51, 83.76, 99.96),
}
PAPER_T7 = {  # (successes, s/sample) for constraint sequences 1, 2, 3
    "A": ((0, 36.39), (8, 11.59), (8, 5.57)),
    "B": ((14, 28.63), (31, 9.79), (31, 6.71)),
    "C": ((0, 17.56), (32, 8.03), (32, 6.43)),
    "D": ((2, 20.61), (38, 7.75), (38, 4.89)),
    "E": ((19, 10.77), (28, 4.20), (29, 2.26)),
    "F": ((10, 25.86), (35, 30.01), (35, 12.40)),
}


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench placement``."""
    p = sub.add_parser("placement", help="robot placement: Tables 5-7 (baselines, ours, IK)")
    p.add_argument("--molds", default="A,B,C,D,E,F", help="comma-separated molds (A..F)")
    p.add_argument("--samples", type=int, default=50, help="samples per method (default 50)")
    p.add_argument("--runs", type=int, default=5, help="seeds for the time to first (default 5)")
    p.add_argument(
        "--b2-samples", type=int, default=2, help="baseline-2 starts per mold (default 2)"
    )
    p.add_argument(
        "--b2-budget", type=float, default=60.0, help="baseline-2 seconds per start (60)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=run)


def _list_sampler(items):
    items = list(items)

    def sample(rng, avoid):
        return [items.pop(0)] if items else []

    return sample


def _solution_time(per_sample_s: float, n: int, successes: int) -> float | None:
    """The paper's time to one solution: time per sample times samples per success."""
    return per_sample_s * n / successes if successes else None


def measure_mold(
    name: str, samples: int, runs: int, b2_samples: int, b2_budget: float, seed: int, cmap
) -> dict:
    """All figures of one mold."""
    from plans.drape.result import drape_job
    from plans.job import builtin_job
    from plans.placement.anytime import anytime_search, layer1_sampler
    from plans.placement.baselines import optimise_placement
    from plans.placement.exact import ExactEvaluator
    from plans.placement.layer1 import FeasibleSet, Layer1
    from plans.placement.tasks import drape_task, placement_roller
    from plans.placement.types import Placement
    from plans.robot.ik import ConstraintSequence as CS

    job = builtin_job(name)
    mold, result = drape_job(job)
    field = mold.distance_field()
    t0 = time.perf_counter()
    task = drape_task(
        result.paths,
        field,
        placement_roller(),
        job.process.roller_speed_mps,
        job.process.drape_force_n,
    )
    prep_s = time.perf_counter() - t0
    fp = mold.footprint
    feasible = FeasibleSet((fp.u_min, fp.u_max, fp.v_min, fp.v_max))
    roller = placement_roller()
    layer1 = Layer1(task, cmap, field=field)
    rng = np.random.default_rng([seed, ord(name)])
    out: dict = {"mold": name, "waypoints": task.n_waypoints, "paths": len(result.paths)}
    out["prep_s"] = prep_s

    # Ours, layer 1: promising samples as the anytime loop gets them (Layer1.promising with
    # n_keep=1), with the random generation and the maximisation of reachability (local
    # search, full-score ranking with the arm screen) timed apart.
    timings: dict[str, float] = {}
    promising: list = []
    avoid: list = []
    while len(promising) < samples:
        got = layer1.promising(feasible, rng, n_keep=1, avoid=avoid, timings=timings)
        if not got:
            continue
        avoid.append(got[0][0].as_vector())
        promising.append(got[0])
    gen_s = timings.get("generate_s", 0.0) / samples
    ls_s = timings.get("maximise_s", 0.0) / samples

    def evaluate_all(items, sequence, use_map=True):
        # Ours may re-assign a failed stroke's TCPs with the map; baseline 1 has no map.
        ev = ExactEvaluator(
            task, roller, field, sequence=sequence, seed=seed, cmap=cmap if use_map else None
        )
        r = anytime_search(
            ev, _list_sampler(items), 1e9, seed=seed, stop_at_first=False, max_samples=len(items)
        )
        times = [e.time_s for e in r.evaluations]
        return r, float(np.mean(times)) if times else 0.0

    seq = {}
    for sq in (CS.SUCCESSIVE, CS.ALL_BUT_COLLISION, CS.ALL_AT_ONCE):
        r, per = evaluate_all(promising, sq)
        seq[sq.value] = {"successes": len(r.verified), "s_per_sample": per}
        print(f"  {name}: sequence {sq.value}: {len(r.verified)}/{samples}", file=sys.stderr)
    ours_l2 = seq[3]["s_per_sample"]
    ours_succ = seq[3]["successes"]
    out["ours"] = {
        "generate_s": gen_s,
        "maximise_s": ls_s,
        "exact_s": ours_l2,
        "successes": ours_succ,
        "s_per_solution": _solution_time(gen_s + ls_s + ours_l2, samples, ours_succ),
    }
    out["sequences"] = seq

    # Baseline 1: random samples, no map, every constraint at once, early stop.
    randoms = [(Placement.from_vector(v), None) for v in feasible.sample(rng, samples)]
    r, per = evaluate_all(randoms, CS.ALL_AT_ONCE, use_map=False)
    out["baseline1"] = {
        "successes": len(r.verified),
        "s_per_sample": per,
        "s_per_solution": _solution_time(per, samples, len(r.verified)),
    }
    print(f"  {name}: baseline 1: {len(r.verified)}/{samples}", file=sys.stderr)

    # Baseline 2: Nelder-Mead on the reachability error, full IK per evaluation.
    ev2 = ExactEvaluator(
        task,
        roller,
        field,
        sequence=CS.ALL_AT_ONCE,
        max_failures=task.n_waypoints + 1,
        seed=seed,
    )
    runs2 = [
        optimise_placement(ev2, Placement.from_vector(v), feasible, budget_s=b2_budget)
        for v in feasible.sample(rng, b2_samples)
    ]
    t2 = [x.time_s for x in runs2]
    succ2 = sum(x.best.verified for x in runs2)
    out["baseline2"] = {
        "samples": b2_samples,
        "successes": succ2,
        "s_per_sample": float(np.mean(t2)) if t2 else 0.0,
        "sd_s": float(np.std(t2)) if t2 else 0.0,
        "s_per_solution": _solution_time(float(np.mean(t2)) if t2 else 0.0, b2_samples, succ2),
        "budget_s": b2_budget,
        "stopped_by_budget": sum(x.stopped_by_budget for x in runs2),
        "evaluations": [x.evaluations for x in runs2],
    }
    print(f"  {name}: baseline 2: {succ2}/{b2_samples}", file=sys.stderr)

    # Time to the first verified placement, the anytime loop as `layup place` runs it.
    ttf = []
    tried = []
    for k in range(runs):
        ev = ExactEvaluator(task, roller, field, seed=seed + k, cmap=cmap)
        r = anytime_search(ev, layer1_sampler(layer1, feasible), 30.0, seed=seed + k)
        ttf.append(r.time_to_first_s)
        tried.append(r.samples_tried)
    found = [t for t in ttf if t is not None]
    out["time_to_first"] = {
        "runs": runs,
        "found": len(found),
        "median_s": statistics.median(found) if len(found) == runs else None,
        "each_s": ttf,
        "samples_tried": tried,
    }
    return out


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the tables (or JSON)."""
    from plans.robot.capability import default_cache_path, load_or_build
    from plans.robot.model import Iiwa14

    molds = [m.strip().upper() for m in args.molds.split(",") if m.strip()]
    bad = [m for m in molds if m not in PAPER_T5]
    if bad or not molds:
        raise LayupError(f"--molds must list molds of {sorted(PAPER_T5)}, got {args.molds!r}")
    if args.samples < 1 or args.runs < 1 or args.b2_samples < 0 or not args.b2_budget > 0:
        raise LayupError("--samples and --runs must be >= 1, --b2-samples >= 0, budget > 0")
    cmap = load_or_build(default_cache_path(), Iiwa14())
    results = []
    for m in molds:
        print(f"mold {m} ...", file=sys.stderr)
        results.append(
            measure_mold(
                m, args.samples, args.runs, args.b2_samples, args.b2_budget, args.seed, cmap
            )
        )
        # One line per mold as it completes: a long run interrupted still leaves its figures.
        print(f"mold {m} done: {json.dumps(results[-1])}", file=sys.stderr)
    out = {
        "samples": args.samples,
        "molds": results,
        "paper": {"table5": PAPER_T5, "table6": PAPER_T6, "table7": PAPER_T7},
    }
    if args.json:
        print(json.dumps(out))
        return 0
    _print(out)
    return 0


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def _print(out: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    n = out["samples"]
    console = Console(width=max(Console().width, 150))
    t5 = Table(title=f"Table 5: baselines (ours measured on {n} samples | paper on 50)")
    for c in (
        "mold",
        "pts",
        "B1 succ",
        "B1 s/smp",
        "B1 s/sol",
        "B2 succ",
        "B2 s/smp",
        "B2 sd",
        "B2 s/sol",
    ):
        t5.add_column(c, justify="right")
    for r in out["molds"]:
        p = PAPER_T5[r["mold"]]
        b1, b2 = r["baseline1"], r["baseline2"]
        t5.add_row(
            r["mold"],
            f"{r['waypoints']} | {p[0]}",
            f"{b1['successes']}/{n} | {p[1]}",
            f"{_f(b1['s_per_sample'])} | {p[2]}",
            f"{_f(b1['s_per_solution'])} | {p[3]}",
            f"{b2['successes']}/{b2['samples']} | {p[4]}",
            f"{_f(b2['s_per_sample'])} | {p[5]}",
            f"{_f(b2['sd_s'])} | {p[6]}",
            f"{_f(b2['s_per_solution'])} | {p[7]}",
        )
    console.print(t5)
    t6 = Table(title="Table 6: ours (measured | paper)")
    for c in (
        "mold",
        "L1 gen s",
        "L1 max s",
        "L2 s",
        "succ",
        "s/sol",
        "vs B1 %",
        "first s",
        "first found",
    ):
        t6.add_column(c, justify="right")
    for r in out["molds"]:
        p = PAPER_T6[r["mold"]]
        o = r["ours"]
        b1 = r["baseline1"]["s_per_solution"]
        imp = (100 * (1 - o["s_per_solution"] / b1)) if (b1 and o["s_per_solution"]) else None
        ttf = r["time_to_first"]
        t6.add_row(
            r["mold"],
            f"{o['generate_s']:.3f} | {p[1]}",
            f"{o['maximise_s']:.3f} | {p[2]}",
            f"{o['exact_s']:.2f} | {p[3]}",
            f"{o['successes']}/{n} | {p[4]}",
            f"{_f(o['s_per_solution'])} | {p[5]}",
            f"{_f(imp, '{:.1f}')} | {p[6]}",
            f"{_f(ttf['median_s'])} (median)",
            f"{ttf['found']}/{ttf['runs']}",
        )
    console.print(t6)
    t7 = Table(title="Table 7: constraint sequences (successes, s per sample; measured | paper)")
    for c in ("mold", "seq 1 (pvfc)", "seq 2 (pvf+c)", "seq 3 (p+vf+c)"):
        t7.add_column(c, justify="right")
    for r in out["molds"]:
        p = PAPER_T7[r["mold"]]
        cells = []
        for k in (1, 2, 3):
            s = r["sequences"][k]
            cells.append(
                f"{s['successes']}/{n}, {s['s_per_sample']:.2f} s | {p[k - 1][0]}, {p[k - 1][1]}"
            )
        t7.add_row(r["mold"], *cells)
    console.print(t7)
