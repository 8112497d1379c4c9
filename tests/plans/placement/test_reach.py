import math

import numpy as np
import pytest

from plans.drape.result import drape_job
from plans.errors import InfeasibleError
from plans.job import Job, MoldSpec, PlySpec, builtin_job
from plans.mold import Mold, builtin_names
from plans.placement.layer1 import FeasibleSet
from plans.placement.reach import check_mold_reach, check_reach, max_reach_m, reach_bound
from plans.placement.tasks import placement_roller
from plans.robot.capability import ArmBounds
from plans.robot.model import Iiwa14
from plans.surface import AnalyticHeightField, Rect, Surface

ROBOT = Iiwa14()
BOUNDS = ArmBounds.of(ROBOT)
TCPS = placement_roller().tcp_candidates()[1]
REACH = max_reach_m(BOUNDS, TCPS)


def plate(side_m: float, height_m: float = 0.05, flange_m: float = 0.02) -> Mold:
    """A flat square plate: its waypoints' reach is known in closed form."""
    field = AnalyticHeightField(lambda x, y: (np.full_like(x, height_m), 0 * x, 0 * y))
    h, f = side_m / 2, flange_m
    return Mold(
        "plate", "flat plate", field, Surface(field, Rect(-h + f, h - f, -h + f, h - f)),
        Rect(-h, h, -h, h), height_m, flange_m,
    )  # fmt: skip


def test_reach_bounds_every_tcp_the_arm_can_put_anywhere():
    # Random joint positions within the limits: no TCP lies farther than the reach.
    lim = ROBOT.limits
    rng = np.random.default_rng(3)
    s = BOUNDS.shoulder
    worst = 0.0
    for q in rng.uniform(lim.q_min, lim.q_max, (300, 7)):
        q[3] = 0.0 if rng.random() < 0.3 else q[3]  # straight elbows reach farthest
        T = ROBOT.fk(q) @ TCPS
        worst = max(worst, float(np.linalg.norm(T[:, :3, 3] - s, axis=1).max()))
    assert worst <= REACH + 1e-9
    assert worst > REACH - 0.05  # and it is not loose: straight arms come close


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_mold_passes(name):
    mold, result = drape_job(builtin_job(name), reach_check=check_mold_reach)
    got = check_mold_reach(mold, np.concatenate([p.positions for p in result.paths]))
    assert got.upper_m < -0.1  # well within reach


def test_bound_on_one_point_matches_closed_form():
    # One point above the centre of a square: the best base stands at the middle of an
    # edge, as close as the ring allows.
    side, z = 1.4, 0.3
    fs = FeasibleSet((-side / 2, side / 2, -side / 2, side / 2))
    got = reach_bound(np.array([[0.0, 0.0, z]]), fs, BOUNDS, REACH)
    exact = math.hypot(side / 2 + fs.min_gap_m, z - BOUNDS.shoulder[2]) - REACH
    assert got.lower_m <= exact <= got.upper_m + 1e-9
    assert got.upper_m - got.lower_m < 0.01


@pytest.mark.parametrize("side", [0.95, 1.2])
def test_a_plate_slightly_too_big_is_refused_with_the_distance(side):
    # A square ply on a plate: from the best base (middle of an edge) its far corners lie
    # hypot(hypot(w/2, side/2 + gap + w/2), z - shoulder) away.
    w = side - 0.1
    link = w / 20
    mold = plate(side)
    job = Job("plate", MoldSpec(builtin="A"), PlySpec(w, w, link))
    gap = FeasibleSet((0, 1, 0, 1)).min_gap_m
    far = math.hypot(math.hypot(w / 2, side / 2 + gap + w / 2), 0.05 - BOUNDS.shoulder[2])
    expected = far - REACH
    if expected <= 0:  # pragma: no cover - the sizes are chosen out of reach
        pytest.skip("reachable")
    with pytest.raises(InfeasibleError, match="out of the draping robot's reach") as exc:
        drape_job(job, mold=mold, reach_check=check_mold_reach)
    msg = str(exc.value)
    mm = float(msg.split(" mm beyond")[0].rsplit(" ", 1)[1])
    # The end points along the rays reach the ply's corners to within a link.
    assert expected * 1e3 - link * 1e3 - 20 <= mm <= expected * 1e3 + 20
    assert "\n" not in msg


def test_a_reachable_plate_passes_and_the_check_is_not_loose():
    mold = plate(0.8)
    job = Job("plate", MoldSpec(builtin="A"), PlySpec(0.7, 0.7, 0.035))
    _, result = drape_job(job, mold=mold, reach_check=check_mold_reach)
    got = check_mold_reach(mold, np.concatenate([p.positions for p in result.paths]))
    assert got.upper_m < 0.0


def test_check_reach_refuses_points_far_away_and_names_the_fix():
    with pytest.raises(InfeasibleError, match="use a smaller ply"):
        check_reach(np.array([[0.0, 0.0, 0.1], [2.5, 0.0, 0.1]]), (-0.2, 2.7, -0.2, 0.2))
