"""Shared, session-wide inputs of the placement tests: a small capability map, mold D."""

import numpy as np
import pytest

from plans.drape.result import drape_job
from plans.job import builtin_job
from plans.placement.tasks import drape_task, placement_roller
from plans.robot.capability import build_capability_map
from plans.robot.model import Iiwa14

# A coarse, quick map (a few seconds): enough to tell reachable regions from far ones.
SMALL_MAP = dict(n_samples=600_000, n_stats=150_000, voxel_m=0.08, seed=5, chunk=150_000,
                 densify=150_000, fill_voxels=30, boundary_voxels=30, ik_per_voxel=2, pool="all")


@pytest.fixture(scope="session")
def cmap():
    return build_capability_map(Iiwa14(), **SMALL_MAP)


@pytest.fixture(scope="session")
def mold_d():
    job = builtin_job("D")
    mold, result = drape_job(job)
    return job, mold, result


@pytest.fixture(scope="session")
def field_d(mold_d):
    return mold_d[1].distance_field()


@pytest.fixture(scope="session")
def small_task(mold_d, field_d):
    """The first strokes of mold D: a real drape task small enough to solve in well under 1 s."""
    job, _, result = mold_d
    return drape_task(result.paths[:10], field_d, placement_roller(),
                      job.process.roller_speed_mps, job.process.drape_force_n)


@pytest.fixture(scope="session")
def box_d(mold_d):
    fp = mold_d[1].footprint
    return (fp.u_min, fp.u_max, fp.v_min, fp.v_max)


def far_vector():
    return np.array([3.0, 3.0, 0.0, 0.0])
