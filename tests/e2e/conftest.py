"""Shared end-to-end fixtures: the small plan bundle that the run and register tests execute."""

from __future__ import annotations

import pytest

from cell.cli import main

#: Mold D with a 150 mm ply in 3 stages: 41 steps, about 2 min of cell time, planned in ~10 s.
SMALL_JOB = (
    "mold: {builtin: D}\nply: {width_mm: 150, length_mm: 150, link_mm: 15}\nexpert: {stages: 3}\n"
)


@pytest.fixture(scope="session")
def small_plan(tmp_path_factory):
    """The small job planned once per test process: its bundle folder."""
    root = tmp_path_factory.mktemp("small")
    job = root / "job.yaml"
    job.write_text(SMALL_JOB)
    assert main(["plan", str(job), "--out", str(root / "plan")]) == 0
    return root / "plan"
