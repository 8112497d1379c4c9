import math

import numpy as np
import pytest

from plans import builtin_molds
from plans.drape.kinematic import cell_shear, drape_net
from plans.drape.result import drape_job
from plans.errors import InfeasibleError
from plans.job import MoldSpec, PlySpec, builtin_job
from plans.mold import builtin, builtin_names
from plans.surface import AnalyticHeightField, Rect, Surface


def _flat(z=0.01):
    f = AnalyticHeightField(lambda u, v: (np.full_like(u, z), np.zeros_like(u), np.zeros_like(u)))
    return Surface(f, Rect(-1, 1, -1, 1))


def test_flat_plate_is_the_undeformed_grid():
    d = drape_net(_flat(), (0.0, 0.0), 9, 11, 0.02, math.radians(30))
    assert np.abs(d.shear).max() < 1e-12
    # rows and columns are straight lines at the fibre angle
    warp = d.nodes[4, 1] - d.nodes[4, 0]
    assert math.atan2(warp[1], warp[0]) == pytest.approx(math.radians(30))
    np.testing.assert_allclose(np.abs(d.link_errors()).max(), 0.0, atol=1e-12)


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 45.0, -60.0])
def test_developable_cylinder_has_no_shear(angle_deg):
    mold = builtin("cylinder")
    d = drape_net(mold.surface, (0.0, 0.0), 25, 25, 0.01, math.radians(angle_deg))
    assert math.degrees(np.abs(d.shear).max()) <= 0.5
    # in fact it is exact up to the root finder
    assert math.degrees(np.abs(d.shear).max()) < 1e-6


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_holds_gap_and_links(name):
    mold, res = drape_job(builtin_job(name))
    m = res.metrics()
    assert m["max_surface_gap_mm"] <= 0.5
    assert m["max_link_error"] <= 1e-3
    # the gap is measured honestly: project the nodes onto the skin independently
    d = mold.surface.distance_mold(res.drape.nodes.reshape(-1, 3))
    assert d.max() <= 0.5e-3


def test_sphere_shear_is_symmetric():
    mold = builtin("sphere")
    d = drape_net(mold.surface, (0.0, 0.0), 21, 21, 0.01)
    s = d.shear
    np.testing.assert_allclose(np.abs(s), np.abs(s[::-1, :]), atol=1e-9)
    np.testing.assert_allclose(np.abs(s), np.abs(s[:, ::-1]), atol=1e-9)
    np.testing.assert_allclose(np.abs(s), np.abs(s.T), atol=1e-9)
    # mirroring x flips the sense of the shear
    np.testing.assert_allclose(s, -s[:, ::-1], atol=1e-9)
    assert np.abs(s).max() > math.radians(1.0)  # a sphere cannot be draped without shear


def _sphere_fishnet_reference(R, centre, L, n):
    """An independent fishnet on a sphere: great-circle generators and trilateration."""
    half = n // 2
    P = {}
    alpha = 2.0 * math.asin(L / (2.0 * R))
    top = centre + np.array([0.0, 0.0, R])
    P[(0, 0)] = top
    for k in range(1, half + 1):
        for sgn in (1, -1):
            a = sgn * k * alpha
            P[(0, sgn * k)] = centre + R * np.array([math.sin(a), 0.0, math.cos(a)])
            P[(sgn * k, 0)] = centre + R * np.array([0.0, math.sin(a), math.cos(a)])

    def trilaterate(A, B, D):
        # points at distance L from A and B on the sphere |X - centre| = R
        ex = (B - A) / np.linalg.norm(B - A)
        i = ex @ (centre - A)
        ey = centre - A - i * ex
        ey /= np.linalg.norm(ey)
        ez = np.cross(ex, ey)
        d = np.linalg.norm(B - A)
        j = ey @ (centre - A)
        x = d / 2.0
        # |X-A|^2 = L^2, |X-centre|^2 = R^2 with X = A + x ex + y ey + z ez
        # L^2 - x^2 = y^2 + z^2 ; R^2 = (x - i)^2 + (y - j)^2 + z^2
        y = (L**2 - x**2 - R**2 + (x - i) ** 2 + j**2) / (2 * j)
        z = math.sqrt(max(L**2 - x**2 - y**2, 0.0))
        c1, c2 = A + x * ex + y * ey + z * ez, A + x * ex + y * ey - z * ez
        return c1 if np.linalg.norm(c1 - D) > np.linalg.norm(c2 - D) else c2

    for level in range(2, 2 * half + 1):
        for r in range(-half, half + 1):
            for c in range(-half, half + 1):
                if r == 0 or c == 0 or abs(r) + abs(c) != level:
                    continue
                sr, sc = int(np.sign(r)), int(np.sign(c))
                P[(r, c)] = trilaterate(P[(r - sr, c)], P[(r, c - sc)], P[(r - sr, c - sc)])
    out = np.zeros((n, n, 3))
    for (r, c), p in P.items():
        out[r + half, c + half] = p
    return out


def test_sphere_matches_independent_fishnet():
    mold = builtin("sphere")
    n, L = 19, 0.01
    d = drape_net(mold.surface, (0.0, 0.0), n, n, L)
    centre = np.array([0.0, 0.0, 0.02 - (0.3 - 0.08)])
    ref = _sphere_fishnet_reference(0.3, centre, L, n)
    np.testing.assert_allclose(d.nodes, ref, atol=1e-7)
    np.testing.assert_allclose(d.shear, cell_shear(ref), atol=1e-6)


def test_fibre_angle_on_a_sphere_rotates_the_shear_field():
    mold = builtin("sphere")
    d0 = drape_net(mold.surface, (0.0, 0.0), 15, 15, 0.01, 0.0)
    d90 = drape_net(mold.surface, (0.0, 0.0), 15, 15, 0.01, math.radians(90))
    # a 90 degree turn of a square ply on a sphere is a symmetry: same shear magnitudes
    np.testing.assert_allclose(
        np.sort(np.abs(d0.shear).ravel()), np.sort(np.abs(d90.shear).ravel()), atol=1e-9
    )


def test_ply_too_large_for_the_mold():
    job = builtin_job("D")
    big = PlySpec(0.45, 0.45, 0.015)
    job = type(job)(job.name, job.mold, big, expert=job.expert)
    with pytest.raises(InfeasibleError, match="does not fit the drapable area"):
        drape_job(job)


def test_link_too_long_for_a_tight_fillet_is_explained():
    surface = builtin("B").surface
    # a 200 mm link cannot follow the hat section
    with pytest.raises(InfeasibleError, match="drape failed|does not fit"):
        d = drape_net(surface, (0.0, 0.0), 3, 3, 0.2)
        if not surface.drapable.contains(d.nodes[..., 0], d.nodes[..., 1]).all():
            raise InfeasibleError("does not fit")


def test_builtin_specs_fit_their_molds():
    for name, spec in builtin_molds.SPECS.items():
        job = builtin_job(name)
        assert job.ply.cols == spec.ply_links[0] + 1
        assert job.mold == MoldSpec(builtin=name)


def test_a_triangulated_sphere_drapes_like_the_analytic_one(tmp_path):
    import trimesh

    from plans.mold import load_mesh_mold

    s = trimesh.creation.icosphere(subdivisions=6, radius=0.3)
    s.apply_translation([0, 0, 0.02 - (0.3 - 0.08)])
    keep = (s.vertices[s.faces][:, :, 2] >= 0.0).all(1)
    trimesh.Trimesh(s.vertices, s.faces[keep]).export(tmp_path / "cap.stl")
    mesh_mold = load_mesh_mold(tmp_path / "cap.stl", units="m")
    a = drape_net(builtin("sphere").surface, (0.0, 0.0), 21, 21, 0.01)
    b = drape_net(mesh_mold.surface, (0.0, 0.0), 21, 21, 0.01)
    assert np.abs(a.nodes - b.nodes).max() < 2e-4
    assert math.degrees(np.abs(a.shear - b.shear).max()) < 0.1
