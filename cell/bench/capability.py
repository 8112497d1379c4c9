"""``layup bench capability``: build time, size, recall and overprediction of the capability map.

Recall is checked on the build's own samples (the summary must lose none) and on fresh ones;
overprediction against the constrained IK, which is also the speed baseline. Measures only.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from plans.errors import LayupError

# The paper's Table 4 and Sec. 7.3: 5398 KB, all of 1e6 samples verified, ~3 % overprediction.
PAPER = {"size_mb": 5.398, "recall": 1.0, "overprediction": 0.03, "speedup": 1000.0}


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench capability``."""
    p = sub.add_parser("capability", help="capability map: build, size, recall, overprediction")
    p.add_argument("--samples", type=float, default=1e7, help="build samples (default 1e7)")
    p.add_argument("--recall-n", type=float, default=1e6, help="fresh configurations (1e6)")
    p.add_argument("--queries", type=int, default=50_000, help="random pose queries (50000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=run)


def measure(samples: int, recall_n: int, queries: int, seed: int, progress=None) -> dict:
    """Build a map and measure it; returns the figures."""
    from plans.robot.capability import (
        CapabilityMap,
        _random_rotations,
        build_capability_map,
        sample_chunk,
    )
    from plans.robot.ik import ConstrainedIk, IkTarget
    from plans.robot.model import Iiwa14

    if samples < 1 or recall_n < 1 or queries < 1:
        raise LayupError("--samples, --recall-n and --queries must be at least 1")
    robot = Iiwa14()
    t0 = time.perf_counter()
    cmap = build_capability_map(robot, n_samples=samples, seed=seed, progress=progress)
    build_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        path = cmap.save(os.path.join(tmp, "capability.npz"))
        size_mb = path.stat().st_size / 1e6
        t0 = time.perf_counter()
        cmap = CapabilityMap.load(path)
        load_s = time.perf_counter() - t0

    # Recall on the build's own first samples: what the summary keeps of what it saw.
    chunk = 200_000
    Q_own = sample_chunk(robot, samples, seed, chunk, 0)[: min(recall_n, chunk)]
    recall_own = float(cmap.accepts(robot.fk_batch(Q_own)).mean())
    rng = np.random.default_rng([seed, 0xF4E5, 7])  # a stream no build chunk uses
    accepted = 0
    query_s = 0.0
    for start in range(0, recall_n, chunk):
        Q = robot.random_configurations(rng, min(chunk, recall_n - start))
        T = robot.fk_batch(Q)
        t0 = time.perf_counter()
        accepted += int(cmap.accepts(T).sum())
        query_s += time.perf_counter() - t0
    recall = accepted / recall_n
    query_us = query_s / recall_n * 1e6
    T1 = robot.fk(np.zeros(7))
    t0 = time.perf_counter()
    for _ in range(200):
        cmap.accepts(T1)
    single_query_us = (time.perf_counter() - t0) / 200 * 1e6

    lo = cmap.grid.origin
    hi = lo + np.array(cmap.grid.shape) * cmap.grid.voxel_m
    Tq = np.tile(np.eye(4), (queries, 1, 1))
    Tq[:, :3, 3] = rng.uniform(lo, hi, size=(queries, 3))
    Tq[:, :3, :3] = _random_rotations(rng, queries)
    acc = cmap.accepts(Tq)
    ik = ConstrainedIk(robot, seed=seed)
    ik_ok = np.zeros(queries, dtype=bool)
    ik_times = []
    for i in np.flatnonzero(acc):
        t0 = time.perf_counter()
        ik_ok[i] = ik.solve(IkTarget(Tq[i]), robot.random_configurations(rng, 1)[0]).success
        ik_times.append(time.perf_counter() - t0)
    over = acc & ~ik_ok
    ik_us = float(np.median(ik_times)) * 1e6 if ik_times else float("nan")
    return {
        "build_s": build_s,
        "load_s": load_s,
        "size_mb": size_mb,
        "samples": samples,
        "occupied_voxels": int((cmap.count > 0).sum()),
        "recall_own": recall_own,
        "recall": recall,
        "recall_n": recall_n,
        "queries": queries,
        "accepted": float(acc.mean()),
        "overprediction": float(over.mean()),
        "overprediction_of_accepted": float(over.sum() / max(acc.sum(), 1)),
        "query_us": query_us,
        "single_query_us": single_query_us,
        "ik_us": ik_us,
        "speedup": ik_us / query_us,
        "paper": PAPER,
        "seed": seed,
    }


def run(args: argparse.Namespace) -> int:
    """Print the capability-map figures as a table or JSON."""
    from rich.console import Console

    from cell.commands._common import stage_progress

    with stage_progress() as report:
        out = measure(int(args.samples), int(args.recall_n), args.queries, args.seed, report)
    if args.json:
        print(json.dumps(out))
        return 0
    from rich.table import Table

    table = Table(title=f"capability map of the iiwa 14 ({out['samples']:.0e} samples)")
    table.add_column("figure")
    table.add_column("ours", justify="right")
    table.add_column("paper", justify="right")
    p = out["paper"]
    rows = [
        ("build s", f"{out['build_s']:.1f}", ""),
        ("load s", f"{out['load_s']:.3f}", ""),
        ("size MB", f"{out['size_mb']:.2f}", f"{p['size_mb']:.2f}"),
        ("occupied voxels", str(out["occupied_voxels"]), ""),
        ("recall, build samples", f"{out['recall_own']:.6f}", f"{p['recall']:.1f}"),
        (f"recall, {out['recall_n']:.0e} fresh samples", f"{out['recall']:.6f}", ""),
        ("accepted of random poses", f"{out['accepted']:.4f}", ""),
        (
            f"overprediction ({out['queries']} queries)",
            f"{out['overprediction']:.4f}",
            f"{p['overprediction']:.2f}",
        ),
        ("overprediction of accepted", f"{out['overprediction_of_accepted']:.4f}", ""),
        ("query us (batched)", f"{out['query_us']:.3f}", ""),
        ("query us (single call)", f"{out['single_query_us']:.1f}", ""),
        ("IK us (median)", f"{out['ik_us']:.0f}", ""),
        ("speedup IK / query", f"{out['speedup']:.0f}x", f"{p['speedup']:.0f}x"),
    ]
    for r in rows:
        table.add_row(*r)
    Console().print(table)
    return 0
