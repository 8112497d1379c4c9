"""``layup bench drape``: partial-drape solve time against free particles (the paper's Fig. 18).

Measures our Newton solve beside its baselines in the same run (L-BFGS, the finite-difference
gradient); it only measures and reports, and changes no planning code or setting.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

DEFAULT_SIZES = (50, 100, 200, 300, 400, 500, 600)
LINK_M = 0.025  # mold C's mesh link (paper Table 1)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench drape`` to the ``bench`` subcommands."""
    p = sub.add_parser(
        "drape",
        help="partial-drape solve time vs free particles (Newton vs L-BFGS, FD gradient)",
    )
    p.add_argument(
        "--sizes",
        default=",".join(str(n) for n in DEFAULT_SIZES),
        help="comma-separated numbers of free particles (default %(default)s)",
    )
    p.add_argument("--moves", type=int, default=15, help="warm-started grasp moves per size")
    p.add_argument(
        "--no-baseline", action="store_true", help="skip L-BFGS and the finite-difference gradient"
    )
    p.add_argument("--json", action="store_true", help="print a JSON list of rows on stdout")
    p.add_argument("--out", type=Path, help="write drape_bench.png (and .json) to this folder")
    p.set_defaults(func=run)


def _parse_sizes(text: str) -> list[int]:
    from plans.errors import JobError

    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise JobError(f"--sizes {text!r}: use comma-separated integers, e.g. 50,100,200") from None
    if not sizes or min(sizes) < 4 or max(sizes) > 5000:
        raise JobError(f"--sizes {text!r}: each size must be 4 to 5000 free particles")
    return sizes


def scenario(n_free: int):
    """A ply conformed along two rows and held at two nodes of its far edge.

    The grid is about square with roughly ``n_free`` free particles; the gripper holds the
    middle of the far edge at 60 % of the ply's length from the conformed edge and 30 % of it
    above the table, so the ply hangs in a loop, as between a drape stage and a grasp.

    Returns:
        ``(model, fixed (rows, cols), targets (rows, cols, 3), grasp columns slice)``.
    """
    from plans.drape.particles import PlyModel

    cols = max(3, int(round(math.sqrt(n_free + 2))))
    rows = max(3, int(round((n_free + 2) / cols)) + 2)
    model = PlyModel(rows, cols, LINK_M)
    fixed = np.zeros(model.shape, bool)
    fixed[:2] = True
    c = cols // 2 - 1
    grasp = slice(c, c + 2)
    fixed[-1, grasp] = True
    targets = model.rest_positions()
    span = (rows - 1) * LINK_M
    targets[-1, grasp, 1] = 0.6 * span
    targets[-1, grasp, 2] = 0.3 * span
    return model, fixed, targets, grasp


def _time_call(fn, min_time: float = 0.05, max_reps: int = 200) -> float:
    reps, t0 = 0, time.perf_counter()
    while True:
        fn()
        reps += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= min_time or reps >= max_reps:
            return elapsed / reps


def _fd_gradient(energy, y: np.ndarray, h: float = 1e-7) -> np.ndarray:
    g = np.empty_like(y)
    for k in range(y.size):
        yp, ym = y.copy(), y.copy()
        yp[k] += h
        ym[k] -= h
        g[k] = (energy(yp) - energy(ym)) / (2.0 * h)
    return g


def measure(n_free: int, moves: int = 15, baseline: bool = True) -> dict:
    """Measure one size; see the module docstring for what each column means."""
    from plans.drape._blas import single_threaded_blas

    # The baselines get the same single-threaded BLAS the solver uses, for a fair comparison.
    with single_threaded_blas():
        return _measure(n_free, moves, baseline)


def _measure(n_free: int, moves: int, baseline: bool) -> dict:
    from scipy.optimize import minimize

    from plans.drape.solver import DrapeSolver

    model, fixed, targets, grasp = scenario(n_free)
    t0 = time.perf_counter()
    solver = DrapeSolver(model)
    solver._plan(fixed.reshape(-1))  # the per-mask setup a fresh stage pays once
    setup_s = time.perf_counter() - t0
    cold_times, cold_cpu, cold = [], [], None
    for _ in range(3):
        c0 = time.process_time()
        cold = solver.solve(fixed, targets)
        cold_cpu.append(time.process_time() - c0)
        cold_times.append(cold.time_s)
    fresh = DrapeSolver(model).solve(fixed, targets)
    # Warm: a location-assignment walk of the grasp point, 10 mm steps in height and depth.
    rng = np.random.default_rng(0)
    state, warm_t, warm_cpu, warm_it, warm_ok = cold, [], [], [], 0
    here = targets.copy()
    for _ in range(moves):
        step = rng.choice([-0.01, 0.01], size=2)
        here = here.copy()
        here[-1, grasp, 1] += step[0]
        here[-1, grasp, 2] += step[1]
        c0 = time.process_time()
        res = solver.solve(fixed, here, warm=state)
        warm_cpu.append(time.process_time() - c0)
        warm_t.append(res.time_s)
        warm_it.append(res.iterations)
        warm_ok += int(res.converged)
        state = res
    plan = solver._plan(fixed.reshape(-1))
    x = cold.positions.reshape(-1, 3)
    grad_s = _time_call(lambda: model._evaluate(x, plan.terms, order=1))
    hess_s = _time_call(lambda: solver._evaluate2(plan, x))
    row = {
        "n_free": int((~fixed).sum()),
        "rows": model.rows,
        "cols": model.cols,
        "setup_s": setup_s,
        "cold_s": float(np.median(cold_times)),
        "cold_cpu_s": float(np.median(cold_cpu)),
        "cold_fresh_s": fresh.time_s,
        "cold_iters": cold.iterations,
        "cold_converged": bool(cold.converged and fresh.converged),
        "warm_median_s": float(np.median(warm_t)),
        "warm_max_s": float(np.max(warm_t)),
        "warm_median_cpu_s": float(np.median(warm_cpu)),
        "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "warm_median_iters": float(np.median(warm_it)),
        "warm_converged": warm_ok / max(moves, 1),
        "grad_s": grad_s,
        "grad_hess_s": hess_s,
    }
    if baseline:
        obj = solver.objective(fixed, targets)
        t0 = time.perf_counter()
        fd_g = _fd_gradient(obj.energy, obj.x0)
        fd_s = time.perf_counter() - t0
        an_g = obj.fun(obj.x0)[1]
        evals = [0]

        def fun(y):
            evals[0] += 1
            return obj.fun(y)

        t0 = time.perf_counter()
        lb = minimize(
            fun,
            obj.x0,
            jac=True,
            method="L-BFGS-B",
            options={"maxiter": 5000, "maxfun": 10000, "gtol": 1e-2 * model.particle_weight_n},
        )
        lbfgs_s = time.perf_counter() - t0
        e_lb = model.energy(obj.positions(lb.x))
        row.update(
            fd_grad_s=fd_s,
            fd_grad_ratio=fd_s / grad_s,
            fd_grad_error=float(np.abs(fd_g - an_g).max() / max(np.abs(an_g).max(), 1e-300)),
            lbfgs_s=lbfgs_s,
            lbfgs_evals=evals[0],
            lbfgs_converged=bool(lb.success),
            lbfgs_energy_gap_j=float(e_lb - cold.energy_j),
            # L-BFGS with the finite-difference gradient needs the same evaluations, each one
            # a finite-difference gradient: the paper's bottleneck.
            fd_lbfgs_est_s=evals[0] * fd_s,
            lbfgs_over_newton=lbfgs_s / row["cold_s"],
        )
    return row


def _table(rows: list[dict]) -> None:
    from rich.console import Console
    from rich.table import Table

    def cell(r: dict, key: str, fmt: str) -> str:
        if key not in r:
            return "-"
        if fmt == "ms":
            return f"{1e3 * r[key]:.1f}"
        return fmt.format(r[key])

    ours = [
        ("free", "n_free", "{:d}"),
        ("grid", "grid", "{}"),
        ("cold ms", "cold_s", "ms"),
        ("cpu", "cold_cpu_s", "ms"),
        ("steps", "cold_iters", "{:d}"),
        ("warm med ms", "warm_median_s", "ms"),
        ("cpu", "warm_median_cpu_s", "ms"),
        ("warm max ms", "warm_max_s", "ms"),
        ("steps", "warm_median_iters", "{:g}"),
        ("grad+hess ms", "grad_hess_s", "ms"),
    ]
    base = [
        ("free", "n_free", "{:d}"),
        ("FD grad ms", "fd_grad_s", "ms"),
        ("FD / analytic", "fd_grad_ratio", "{:.0f}x"),
        ("L-BFGS ms", "lbfgs_s", "ms"),
        ("L-BFGS evals", "lbfgs_evals", "{:d}"),
        ("L-BFGS / Newton cold", "lbfgs_over_newton", "{:.1f}x"),
        ("L-BFGS + FD grad (est.) s", "fd_lbfgs_est_s", "{:.1f}"),
    ]
    console = Console()
    for title, cols in (
        ("partial-drape solve, Newton with banded Cholesky (cf. paper Fig. 18)", ours),
        ("baselines in the same run: L-BFGS (the paper's optimiser), FD gradient", base),
    ):
        if cols is base and "lbfgs_s" not in rows[0]:
            continue
        t = Table(title=title)
        for name, _, _ in cols:
            t.add_column(name, justify="right")
        for r in rows:
            r = dict(r, grid=f"{r['rows']}x{r['cols']}")
            t.add_row(*(cell(r, key, fmt) for _, key, fmt in cols))
        console.print(t)
    bad = [r["n_free"] for r in rows if not r["cold_converged"] or r["warm_converged"] < 1.0]
    if bad:
        console.print(f"[red]solves that did not converge at n_free = {bad}[/red]")
    load = rows[0].get("load_avg_1min")
    console.print(
        "targets: warm median <= 50 ms and cold <= 500 ms up to 500 free particles (wall time; "
        "cpu = process time, which other jobs on the machine inflate less); est. = L-BFGS "
        "evaluations x one finite-difference gradient"
        + (f"; load average at start {load:.1f} on {os.cpu_count()} cores" if load else "")
    )


def _plot(rows: list[dict], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["n_free"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(n, [r["warm_median_s"] for r in rows], "o-", label="Newton, warm (median)")
    ax.plot(n, [r["cold_s"] for r in rows], "s-", label="Newton, cold")
    if "lbfgs_s" in rows[0]:
        ax.plot(n, [r["lbfgs_s"] for r in rows], "^-", label="L-BFGS, analytic gradient")
        ax.plot(n, [r["fd_lbfgs_est_s"] for r in rows], "v--", label="L-BFGS, FD gradient (est.)")
    ax.axhline(0.05, color="grey", lw=0.8, ls=":")
    ax.axhline(0.5, color="grey", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("free particles")
    ax.set_ylabel("time per solve (s)")
    ax.set_title("Partial-drape solve time (cf. paper Fig. 18)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "drape_bench.png"
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the table (or JSON)."""
    sizes = _parse_sizes(args.sizes)
    rows = [measure(n, moves=args.moves, baseline=not args.no_baseline) for n in sizes]
    if args.out is not None:
        _plot(rows, args.out)
        (args.out / "drape_bench.json").write_text(json.dumps(rows, indent=1))
    if args.json:
        print(json.dumps(rows))
    else:
        _table(rows)
    return 0
