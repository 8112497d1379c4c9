"""``layup bench ...``: performance measurements that print a table (or ``--json``).

Each benchmark lives in its own module under ``cell/bench`` and registers itself here; a
benchmark always measures its baseline in the same run and reports ratios.
"""

from __future__ import annotations

import argparse
import importlib

BENCH_MODULES: tuple[str, ...] = (
    "cell.bench.ik",
    "cell.bench.capability",
    "cell.bench.placement",
    "cell.bench.drape",
    "cell.bench.grasp",
    "cell.bench.sim",
    "cell.bench.motion",
    "cell.bench.run",
    "cell.bench.register",
    "cell.bench.large",
    "cell.bench.laminate",
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` subcommand and its benchmarks."""
    parser = sub.add_parser("bench", help="run a benchmark and print a table")
    bench_sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name in BENCH_MODULES:
        importlib.import_module(name).register(bench_sub)
