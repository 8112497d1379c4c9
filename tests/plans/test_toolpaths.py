import numpy as np
import pytest

from plans.drape.result import drape_job
from plans.errors import InfeasibleError
from plans.job import StrokeSpec, builtin_job
from plans.material import Process
from plans.mold import builtin
from plans.toolpaths import geodesic, stroke_paths


def test_geodesic_on_a_sphere_is_a_great_circle():
    mold = builtin("sphere")
    s = mold.surface
    a = s.point(np.array(-0.08), np.array(-0.03))
    b = s.point(np.array(0.07), np.array(0.06))
    curve = geodesic(s, a, b, 0.005)
    centre = np.array([0.0, 0.0, 0.02 - (0.3 - 0.08)])
    normal = np.cross(a - centre, b - centre)
    normal /= np.linalg.norm(normal)
    assert np.abs((curve - centre) @ normal).max() < 2e-5  # in the great circle's plane
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    assert seg.max() <= 0.005 and np.ptp(seg) < 1e-4  # evenly spaced
    # and shorter than the curve over the straight top-view line
    t = np.linspace(0, 1, 200)[:, None]
    uv = (1 - t) * a[:2] + t * b[:2]
    naive = s.point(uv[:, 0], uv[:, 1])
    assert seg.sum() < np.linalg.norm(np.diff(naive, axis=0), axis=1).sum()


@pytest.fixture(scope="module")
def result_c():
    return drape_job(builtin_job("C"))


def test_frames_are_right_handed_with_z_into_the_mold_and_x_along_travel(result_c):
    mold, res = result_c
    for p in res.paths:
        R = p.rotations
        np.testing.assert_allclose(
            np.einsum("nji,njk->nik", R, R), np.tile(np.eye(3), (len(R), 1, 1)), atol=1e-9
        )
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
        np.testing.assert_allclose(R[:, :, 2], -mold.normal(p.positions[:, :2]), atol=1e-6)
        travel = np.diff(p.positions, axis=0)
        assert (np.einsum("ij,ij->i", travel, R[:-1, :, 0]) > 0).all()
        assert np.abs(mold.surface.distance_mold(p.positions)).max() < 1e-6


def test_paths_cover_every_stage_with_roller_spacing(result_c):
    mold, res = result_c
    stages = {p.stage for p in res.paths}
    assert stages == set(range(1, res.expert.n_stages + 1))
    spacing = Process().waypoint_spacing_m
    for p in res.paths:
        assert np.linalg.norm(np.diff(p.positions, axis=0), axis=1).max() <= spacing + 1e-9
    # every node of the ply lies within a roller width of some stroke of its stage
    width = Process().roller_width_m
    for s in range(1, res.expert.n_stages + 1):
        pts = np.concatenate([p.positions for p in res.paths if p.stage == s])
        nodes = res.drape.nodes[res.expert.stage == s]
        d = np.linalg.norm(nodes[:, None, :] - pts[None, :, :], axis=2).min(1)
        assert d.max() < width


def test_expert_strokes():
    mold = builtin("D")
    strokes = ((StrokeSpec((0.0, 0.0), (0.08, 0.02)),), (StrokeSpec((0.0, 0.0), (-0.08, 0.0)),))
    paths = stroke_paths(mold, strokes, Process())
    assert [p.stage for p in paths] == [1, 2]
    np.testing.assert_allclose(paths[0].positions[-1, :2], (0.08, 0.02), atol=1e-6)
    with pytest.raises(InfeasibleError, match="off mold"):
        stroke_paths(mold, ((StrokeSpec((0.0, 0.0), (0.5, 0.0)),),), Process())
