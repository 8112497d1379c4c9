"""The small grasp problem the grasp tests share: an 8 x 8 cm ply on the sphere, 3 stages."""

import pytest
from grasp_jobs import small_job

from plans.drape.result import drape_job
from plans.grasp.problem import GraspProblem, GraspSettings


@pytest.fixture(scope="module")
def small():
    mold, res = drape_job(small_job())
    settings = GraspSettings(max_height_m=0.06, step_m=0.01, y_range_m=0.06)
    return GraspProblem(res, mold.distance_field(), settings=settings)
