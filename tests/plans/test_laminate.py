"""A laminate's plies: seeds per ply, outlines on the net, and the fit of each on its stack."""

import pytest

from plans.errors import JobError
from plans.job import parse_job
from plans.laminate import check_ply_fits, outline_mask, ply_seed

HEAD = "mold: {builtin: D}\nply: {width_mm: 240, length_mm: 240, link_mm: 15}\nplies:\n"


def test_each_ply_has_its_own_seed_fixed_by_the_jobs_seed_and_its_index():
    seeds = [ply_seed(0, k) for k in range(15)]
    assert len(set(seeds)) == 15 and seeds == [ply_seed(0, k) for k in range(15)]
    assert ply_seed(1, 0) != ply_seed(0, 0)
    # A ply's next seeds, when its first finds no plan, are its own too.
    again = [ply_seed(0, 3, j) for j in range(3)]
    assert again[0] == seeds[3] and len(set(again + seeds)) == 17


def test_a_polygon_outline_selects_the_nets_nodes_inside_it():
    job = parse_job(HEAD + "  - {polygon_mm: [[-50, -50], [50, -50], [0, 70]]}\n")
    lp = job.plies[0]
    mask = outline_mask(lp.ply, lp.outline_xy)
    assert mask.shape == (lp.ply.rows, lp.ply.cols) == (11, 9)
    rs, cs = (lp.ply.rows - 1) // 2, (lp.ply.cols - 1) // 2
    assert mask[rs, cs] and not mask[0, 0] and not mask[-1, 0]  # the seed in, corners out
    assert mask[rs - 3, cs - 3] and mask[rs + 4, cs] and not mask[rs + 4, cs + 2]
    assert outline_mask(job.ply_job(0).ply, None).all()


def test_a_square_outline_at_45_deg_fits_where_the_square_ply_turned_by_45_does_not():
    job = parse_job(
        HEAD + "  - {fiber_angle_deg: 45}\n"
        "  - {polygon_mm: [[-120, -120], [120, -120], [120, 120], [-120, 120]], "
        "fiber_angle_deg: 45}\n"
    )
    with pytest.raises(JobError) as err:
        check_ply_fits(job, 0)
    msg = str(err.value)
    assert msg.startswith("<job>: line 4: ply 1's rectangle (240 x 240 mm at 45 deg) does not fit")
    assert "make the ply smaller" in msg and "\n" not in msg
    got = check_ply_fits(job, 1)
    assert got["index"] == 1 and got["offset_m"] == pytest.approx(0.25e-3)
    lp = job.plies[1]
    assert (
        got["nodes"] == int(outline_mask(lp.ply, lp.outline_xy).sum()) < lp.ply.rows * lp.ply.cols
    )
