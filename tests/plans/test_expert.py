import numpy as np
import pytest

from plans.drape.kinematic import drape_net
from plans.errors import InfeasibleError, JobError
from plans.expert import (
    GRASP1,
    GRASP2,
    ON_LINE,
    band_stages,
    expert_input,
    geodesic_distance,
    line_partition,
    polygon_stages,
)
from plans.job import ExpertSpec
from plans.mold import builtin


@pytest.fixture(scope="module")
def drape_d():
    return drape_net(builtin("D").surface, (0.0, 0.0), 17, 17, 0.015)


def test_geodesic_distance_on_a_flat_net_is_nearly_euclidean():
    rows = cols = 21
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    nodes = np.stack([c * 0.01, r * 0.01, np.zeros_like(r, float)], -1)
    g = geodesic_distance(nodes, (10, 10))
    exact = np.hypot(r - 10, c - 10) * 0.01
    assert g[10, 10] == 0.0
    assert np.abs(g - exact).max() / exact.max() < 0.03  # knight moves: < 3 % metric error


def test_bands_grow_outwards_and_cover_every_stage(drape_d):
    ex = expert_input(drape_d, ExpertSpec(), 12)
    assert ex.n_stages == 12
    assert ex.stage[drape_d.seed_node] == 1
    assert set(np.unique(ex.stage)) == set(range(1, 13))
    # a node conformed later is never closer to the seed than one conformed earlier's band
    for s in range(1, 12):
        assert ex.geodesic[ex.stage == s].max() <= ex.geodesic[ex.stage == s + 1].min() + 1e-12
    assert set(ex.automatic) == {"stages", "partition", "grasp_edges"}


def test_too_many_stages():
    g = np.array([[0.0, 1.0]])
    with pytest.raises(InfeasibleError, match="too many"):
        band_stages(g, 3)


def test_partition_splits_along_the_long_axis(drape_d):
    ex = expert_input(drape_d, ExpertSpec(), 12)
    part = ex.partition
    assert (part[:, 8] == ON_LINE).all()
    assert (part[:, :8] == GRASP1).all() and (part[:, 9:] == GRASP2).all()
    # by default each robot holds the far edge of its half: 16 grasp points each
    assert {g.edge for g in ex.grasp_points_of(0)} == {"x_min"}
    assert {g.edge for g in ex.grasp_points_of(1)} == {"x_max"}
    assert len(ex.grasp_points_of(0)) == len(ex.grasp_points_of(1)) == 16


def test_grasp_points_are_edge_midpoints_with_availability(drape_d):
    ex = expert_input(drape_d, ExpertSpec(), 12)
    for g in ex.grasp_points:
        a, b = g.nodes
        assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1
        assert a[0] in (0, 16) or a[1] in (0, 16)
        np.testing.assert_allclose(g.position, 0.5 * (drape_d.nodes[a] + drape_d.nodes[b]))
        assert g.last_stage == min(ex.stage[a], ex.stage[b])
        assert g.available(1) and g.available(g.last_stage) and not g.available(g.last_stage + 1)
        assert ex.partition[a] in (g.robot, ON_LINE) and ex.partition[b] in (g.robot, ON_LINE)


def test_expert_edges_restrict_grasp_points(drape_d):
    spec = ExpertSpec(grasp_edges={"grasp1": ("x_min",), "grasp2": ("x_max",)})
    ex = expert_input(drape_d, spec, 12)
    assert {g.edge for g in ex.grasp_points_of(0)} == {"x_min"}
    assert {g.edge for g in ex.grasp_points_of(1)} == {"x_max"}


def test_expert_line_partition(drape_d):
    part = line_partition(drape_d.nodes, ((-0.2, 0.0), (0.2, 0.0)), drape_d.link_m)
    assert (part[drape_d.nodes[..., 1] > 0.005] == GRASP1).all()
    assert (part[drape_d.nodes[..., 1] < -0.005] == GRASP2).all()
    with pytest.raises(JobError, match="no ply node"):
        line_partition(drape_d.nodes, ((-0.2, 0.5), (0.2, 0.5)), drape_d.link_m)


def test_polygon_stages(drape_d):
    inner = ((-0.05, -0.05), (0.05, -0.05), (0.05, 0.05), (-0.05, 0.05))
    outer = ((-1, -1), (1, -1), (1, 1), (-1, 1))
    st = polygon_stages(drape_d.nodes, (inner, outer))
    assert st[drape_d.seed_node] == 1 and st[0, 0] == 2
    with pytest.raises(JobError, match="uncovered"):
        polygon_stages(drape_d.nodes, (inner,))


def test_every_stage_has_grasp_points(drape_d):
    ex = expert_input(drape_d, ExpertSpec(), 12)
    for robot in (0, 1):
        for s in range(1, 13):
            assert any(g.available(s) for g in ex.grasp_points_of(robot))


def test_no_grasp_point_left_is_an_error(drape_d):
    # grasp2 may only use the x_min edge, which lies wholly in grasp1's half
    spec = ExpertSpec(grasp_edges={"grasp1": ("x_min",), "grasp2": ("x_min",)})
    with pytest.raises(JobError, match="no grasp point is left for grasp2"):
        expert_input(drape_d, spec, 12)


def test_bands_from_the_partition_line(drape_d):
    ex = expert_input(drape_d, ExpertSpec(band_origin="partition"), 6)
    # strips parallel to the partition (a column of the net) growing towards the far edges
    for c in range(17):
        assert len(set(ex.stage[:, c].tolist())) <= 2  # a strip crosses a column at most once
    assert (ex.stage[:, 8] == 1).all()
    assert ex.stage[8, 0] == ex.stage[8, 16] == 6


def test_every_builtin_keeps_grasp_points_in_every_stage():
    from plans.drape.result import drape_job
    from plans.job import builtin_job

    for name in "ABCDE":
        _, res = drape_job(builtin_job(name))
        for robot in (0, 1):
            for s in range(1, res.expert.n_stages + 1):
                assert any(g.available(s) for g in res.expert.grasp_points_of(robot)), (name, s)


def test_equal_share_bands():
    g = np.linspace(0.0, 1.0, 101) ** 2  # distances crowding near the seed
    st = band_stages(g.reshape(1, -1), 4, equal_share=True)
    counts = np.bincount(st.ravel())[1:]
    assert counts.max() - counts.min() <= 1
    assert (np.diff(st.ravel()) >= 0).all()


@pytest.mark.parametrize("angle_deg", [0, 30, 60, 90, -90, -60])
def test_the_automatic_partition_gives_grasp1_the_molds_minus_x_half_at_any_fibre_angle(
    angle_deg,
):
    """A square ply's halves are the mold's -x and +x halves however its fibres turn, and each
    robot holds the far edge of its own half."""
    drape = drape_net(builtin("D").surface, (0.0, 0.0), 11, 11, 0.015, np.radians(angle_deg))
    ex = expert_input(drape, ExpertSpec(n_stages=3))
    x = drape.nodes[..., 0]
    assert x[ex.partition == GRASP1].mean() < -0.02 < 0.02 < x[ex.partition == GRASP2].mean()
    for robot, sign in ((0, -1), (1, 1)):
        gx = np.array([g.position[0] for g in ex.grasp_points_of(robot)])
        assert len(gx) and np.all(sign * gx > 0.02), (robot, gx)
