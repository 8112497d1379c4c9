"""``layup bench drape`` runs end to end on a small size and reports every column."""

from __future__ import annotations

import argparse
import json

import pytest

from cell.bench import drape as bench
from plans.errors import JobError


def parse(argv):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="bench")
    bench.register(sub)
    return parser.parse_args(["drape", *argv])


def test_bench_drape_json_rows(capsys, tmp_path):
    args = parse(["--sizes", "20", "--moves", "2", "--json", "--out", str(tmp_path)])
    assert args.func(args) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 1
    row = rows[0]
    for key in (
        "n_free", "cold_s", "cold_iters", "warm_median_s", "warm_median_iters", "grad_s",
        "fd_grad_s", "fd_grad_ratio", "lbfgs_s", "lbfgs_evals", "fd_lbfgs_est_s",
    ):
        assert key in row
    assert row["cold_converged"] and row["warm_converged"] == 1.0
    # The analytic gradient agrees with finite differences and is much cheaper.
    assert row["fd_grad_error"] < 1e-4
    assert row["fd_grad_ratio"] > 5
    # L-BFGS reaches the Newton answer (to its looser tolerance).
    assert abs(row["lbfgs_energy_gap_j"]) < 1e-4
    assert (tmp_path / "drape_bench.png").stat().st_size > 1000


def test_bench_drape_table_without_baselines(capsys):
    args = parse(["--sizes", "12", "--moves", "1", "--no-baseline"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "warm" in out and "cold" in out


def test_bench_drape_bad_sizes():
    args = parse(["--sizes", "ten"])
    with pytest.raises(JobError, match="--sizes"):
        args.func(args)
