"""``layup bench ik``: success rate and solve time of the constrained IK on random reachable poses.

Also times forward kinematics, single (pinocchio) against batched (numpy), in the same run.
Measures only; it changes nothing and writes no files.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from plans.errors import LayupError

# A published reference on the same arm (TRAC-IK on the iiwa, 6-D pose, random reachable poses).
REFERENCE = {"solver": "TRAC-IK", "success": 0.9984, "median_ms": 0.31}


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench ik``."""
    p = sub.add_parser("ik", help="IK success rate and time per solve; FK single vs batched")
    p.add_argument("--n", type=int, default=1000, help="number of random poses (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=run)


def _ik_case(ik, targets, starts) -> dict:
    times = np.empty(len(targets))
    ok = np.zeros(len(targets), dtype=bool)
    iters = np.empty(len(targets))
    failed: dict[str, int] = {}
    for i, (target, q0) in enumerate(zip(targets, starts, strict=True)):
        t0 = time.perf_counter()
        res = ik.solve(target, q0)
        times[i] = time.perf_counter() - t0
        ok[i] = res.success
        iters[i] = res.iterations
        if not res.success:
            failed[res.failed.value] = failed.get(res.failed.value, 0) + 1
    ms = times * 1e3
    return {
        "n": len(targets),
        "success": float(ok.mean()),
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "mean_ms": float(ms.mean()),
        "median_iterations": float(np.median(iters)),
        "failed": failed,
    }


def measure(n: int, seed: int) -> dict:
    """Run the benchmark and return its figures (times in ms or us as named)."""
    from plans.robot.ik import ConstrainedIk, IkSettings, IkTarget
    from plans.robot.model import Iiwa14
    from plans.robot.tools import Roller

    if n < 1:
        raise LayupError(f"--n must be at least 1, got {n}")
    rng = np.random.default_rng(seed)
    robot = Iiwa14()
    Q = robot.random_configurations(rng, n)
    Q0 = robot.random_configurations(rng, n)  # starts drawn apart from the solutions

    pose = _ik_case(ConstrainedIk(robot, seed=seed), [IkTarget(robot.fk(q)) for q in Q], Q0)

    roller = Roller()
    rrobot = Iiwa14(payload=roller.payload)
    cone = np.deg2rad(10.0)
    targets = [
        IkTarget(rrobot.kinematics(q, roller.T_flange_tcp)[0], roller.T_flange_tcp, cone) for q in Q
    ]
    settings = IkSettings(contact_force_n=25.0)
    roll = _ik_case(ConstrainedIk(rrobot, settings, seed=seed), targets, Q0)

    n_fk = max(20_000, n)
    Q_fk = robot.random_configurations(rng, n_fk)
    t0 = time.perf_counter()
    for q in Q_fk:
        robot.fk(q)
    single_us = (time.perf_counter() - t0) / n_fk * 1e6
    t0 = time.perf_counter()
    robot.fk_batch(Q_fk)
    batch_us = (time.perf_counter() - t0) / n_fk * 1e6
    return {
        "ik_pose": pose,
        "ik_roller": roll,
        "fk": {
            "n": n_fk,
            "single_us": single_us,
            "batched_us": batch_us,
            "speedup": single_us / batch_us,
        },
        "reference": REFERENCE,
        "seed": seed,
    }


def run(args: argparse.Namespace) -> int:
    """Print the IK and FK figures as a table or JSON."""
    out = measure(args.n, args.seed)
    if args.json:
        print(json.dumps(out))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"IK on {args.n} random reachable poses of the iiwa 14 (seed {args.seed})")
    table.add_column("case", no_wrap=True)
    for col in ("ok %", "med ms", "p95 ms", "mean ms", "iters", "failed"):
        table.add_column(col, justify="right")
    cases = (
        ("6-D flange pose", out["ik_pose"]),
        ("roller 1-axis 10deg 25N", out["ik_roller"]),
    )
    for name, r in cases:
        table.add_row(
            name,
            f"{100 * r['success']:.2f}",
            f"{r['median_ms']:.3f}",
            f"{r['p95_ms']:.3f}",
            f"{r['mean_ms']:.3f}",
            f"{r['median_iterations']:g}",
            ", ".join(f"{k}: {v}" for k, v in r["failed"].items()) or "-",
        )
    ref = out["reference"]
    table.add_row(
        f"reference {ref['solver']}",
        f"{100 * ref['success']:.2f}",
        f"{ref['median_ms']:.2f}",
        "",
        "",
        "",
        "",
    )
    fk = out["fk"]
    fk_table = Table(title=f"forward kinematics, {fk['n']} configurations")
    for col in ("single (pinocchio) us", "batched (numpy) us per config", "speedup"):
        fk_table.add_column(col)
    fk_table.add_row(f"{fk['single_us']:.2f}", f"{fk['batched_us']:.3f}", f"{fk['speedup']:.1f}x")
    console = Console()
    console.print(table)
    console.print(fk_table)
    return 0
