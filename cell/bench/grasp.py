"""``layup bench grasp``: our grasp search against brute force, beside the paper's Tables 2-3.

Per mold and robot, in one run: brute force (every node), ours (Algorithm 1), the cost of a
random initial path and of the heuristic's initial path, each with a fresh set of workers.
Every row also carries ``reference_s``, the time of a fixed one-core workload averaged over the
start and the end of the run, to compare runs made at different machine speeds.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np

from plans.errors import LayupError

# Paper Table 2: (baseline nodes, baseline time s, our nodes, our time s) per robot.
PAPER_TABLE2 = {
    "A": ((22, 43.10, 7, 4.17), (22, 35.45, 5, 2.60)),
    "B": ((50, 164.76, 14, 17.90), (73, 223.09, 47, 61.67)),
    "C": ((102, 742.11, 25, 113.89), (230, 2041.40, 66, 386.83)),
    "D": ((94, 479.35, 24, 52.51), (154, 762.38, 81, 185.49)),
    "E": ((300, 695.21, 193, 211.12), (210, 785.49, 76, 125.94)),
}
# Paper Table 3: (random initial, heuristic initial, optimal) cost per robot.
PAPER_TABLE3 = {
    "A": ((0.36, 0.10, 0.10), (0.38, 0.13, 0.13)),
    "B": ((0.71, 0.20, 0.19), (1.42, 0.87, 0.75)),
    "C": ((0.85, 0.64, 0.33), (1.60, 0.93, 0.92)),
    "D": ((0.67, 0.34, 0.31), (1.37, 0.84, 0.62)),
    "E": ((2.31, 1.41, 1.29), (1.32, 0.91, 0.86)),
}


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench grasp``."""
    p = sub.add_parser("grasp", help="grasp search vs brute force (paper Tables 2 and 3)")
    p.add_argument("--molds", default="A,B,C,D,E", help="comma-separated built-in molds")
    p.add_argument(
        "--time-limit",
        type=float,
        default=120.0,
        metavar="S",
        help="time limit of our anytime search per robot, s",
    )
    p.add_argument("--workers", type=int, default=None, metavar="N")
    p.add_argument("--seed", type=int, default=0, help="seed of the random initial path")
    p.add_argument("--json", action="store_true", help="print a JSON list of rows")
    p.set_defaults(func=run)


def _cpu_s() -> float:
    """Processor seconds of this process and its reaped children (the search's workers).

    Unlike the wall time, it does not grow when other work, or another machine on the same
    host, takes the processors; a search on ``n`` workers takes at least ``cpu / n`` of wall.
    """
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + ch.ru_utime + ch.ru_stime


def reference_s() -> float:
    """Seconds of a fixed workload on one core: mold A's grasp1 probes, in this process.

    The targets are absolute times, and a shared machine runs the same code up to half again
    as slowly from one hour to the next; a run's times are read against its own reference.
    """
    from plans.drape.result import drape_job
    from plans.grasp.problem import GraspProblem
    from plans.grasp.search import Evaluator, _probe_all
    from plans.job import builtin_job

    job = builtin_job("A")
    mold, result = drape_job(job)
    problem = GraspProblem(result, mold.distance_field(), job.material)
    with Evaluator(problem, 1) as ev:
        t0 = time.perf_counter()
        _probe_all(problem, ev, 0)
        return time.perf_counter() - t0


def run(args: argparse.Namespace) -> int:
    """Run the comparison and print it."""
    from plans.drape.result import drape_job
    from plans.grasp.problem import ROBOT_NAMES, GraspProblem
    from plans.grasp.search import Evaluator, brute_force, plan_robot, random_initial_path
    from plans.job import builtin_job

    if args.workers is not None and args.workers < 1:
        raise LayupError(f"--workers must be at least 1, not {args.workers}")
    molds = [m.strip() for m in args.molds.split(",") if m.strip()]
    unknown = [m for m in molds if m not in PAPER_TABLE2]
    if unknown:
        raise LayupError(f"bench grasp covers molds A-E (the paper's Table 2); not {unknown[0]}")
    rows = []
    ref_before = reference_s()
    for name in molds:
        job = builtin_job(name)
        mold, result = drape_job(job)
        try:
            problem = GraspProblem(result, mold.distance_field(), job.material)
        except LayupError as exc:  # report the mold and go on with the others
            rows.append({"mold": name, "robot": "-", "error": str(exc)})
            continue
        for robot in (0, 1):
            c0 = _cpu_s()
            with Evaluator(problem, args.workers) as ev:
                ours = plan_robot(problem, robot, ev, args.time_limit)
            our_cpu = _cpu_s() - c0
            with Evaluator(problem, args.workers) as ev:
                rand = random_initial_path(problem, robot, ev, np.random.default_rng(args.seed))
            c0 = _cpu_s()
            with Evaluator(problem, args.workers) as ev:
                bf = brute_force(problem, robot, ev)
            bf_cpu = _cpu_s() - c0
            p2, p3 = PAPER_TABLE2[name][robot], PAPER_TABLE3[name][robot]
            rows.append(
                {
                    "mold": name,
                    "robot": ROBOT_NAMES[robot],
                    "bf_nodes": bf.nodes_evaluated,
                    "bf_time_s": round(bf.time_s, 3),
                    "bf_cpu_s": round(bf_cpu, 3),
                    "bf_cost": bf.path.cost,
                    "our_nodes": ours.nodes_evaluated,
                    "our_time_s": round(ours.time_s, 3),
                    "our_cpu_s": round(our_cpu, 3),
                    "our_cost": ours.path.cost,
                    "time_reduction_pct": round(100.0 * (1.0 - ours.time_s / bf.time_s), 2),
                    "cost_gap_pct": round(100.0 * (ours.path.cost / bf.path.cost - 1.0), 3),
                    "random_initial_cost": rand.cost,
                    "heuristic_initial_cost": ours.initial_cost,
                    "stop_reason": ours.stop_reason,
                    "paper_bf_nodes": p2[0],
                    "paper_bf_time_s": p2[1],
                    "paper_our_nodes": p2[2],
                    "paper_our_time_s": p2[3],
                    "target_time_s": round(0.1 * p2[3], 3),
                    "paper_random_initial": p3[0],
                    "paper_heuristic_initial": p3[1],
                    "paper_optimal": p3[2],
                }
            )
    ref = round(0.5 * (ref_before + reference_s()), 3)
    for r in rows:
        r["reference_s"] = ref
    if args.json:
        print(json.dumps(rows))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title="grasp search: brute force vs ours (paper's figures in brackets)")
    for col in (
        "mold",
        "robot",
        "BF nodes",
        "BF time s",
        "our nodes",
        "our time s",
        "our cpu s",
        "target s",
        "% time cut",
        "BF cost",
        "our cost",
        "gap %",
        "random init",
        "heuristic init",
    ):
        t.add_column(col, justify="right")
    for r in rows:
        if "error" in r:
            t.add_row(r["mold"], "-", f"error: {r['error']}")
            continue
        t.add_row(
            r["mold"],
            r["robot"],
            f"{r['bf_nodes']} [{r['paper_bf_nodes']}]",
            f"{r['bf_time_s']:.1f} [{r['paper_bf_time_s']:.0f}]",
            f"{r['our_nodes']} [{r['paper_our_nodes']}]",
            f"{r['our_time_s']:.1f} [{r['paper_our_time_s']:.1f}]",
            f"{r['our_cpu_s']:.1f}",
            f"{r['target_time_s']:.2f}",
            f"{r['time_reduction_pct']:.1f}",
            f"{r['bf_cost']:.3f} [{r['paper_optimal']:.2f}]",
            f"{r['our_cost']:.3f}",
            f"{r['cost_gap_pct']:.2f}",
            f"{r['random_initial_cost']:.3f} [{r['paper_random_initial']:.2f}]",
            f"{r['heuristic_initial_cost']:.3f} [{r['paper_heuristic_initial']:.2f}]",
        )
    console = Console(width=200)
    console.print(t)
    console.print(
        f"reference workload (mold A's grasp1 probes on one core, before and after): {ref:.2f} s"
    )
    return 0
