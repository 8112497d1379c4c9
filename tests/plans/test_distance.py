import numpy as np
import pytest

from plans.distance import _column_sdf, _envelope, _layer
from plans.mold import builtin


def test_envelope_is_the_brute_force_transform():
    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 40):
        f = rng.uniform(0.0, 0.01, n) * (rng.random(n) < 0.7)
        d = np.empty(n)
        _envelope(f, 0.005, d, np.empty(n, dtype=np.int64), np.empty(n + 1))
        p = np.arange(n)
        brute = ((0.005 * (p[:, None] - p[None, :])) ** 2 + f[None, :]).min(axis=1)
        np.testing.assert_allclose(d, brute, rtol=0, atol=1e-15)


def test_layer_is_the_brute_force_2d_transform():
    rng = np.random.default_rng(1)
    g = rng.uniform(0.0, 1e-3, (9, 13))
    out = np.empty_like(g)
    _layer(g, 0.01, out)
    i, j = np.meshgrid(np.arange(9), np.arange(13), indexing="ij")
    q = np.stack([i.ravel(), j.ravel()], 1)
    d2 = (0.01**2) * ((q[:, None, :] - q[None, :, :]) ** 2).sum(-1) + g.ravel()[None, :]
    np.testing.assert_allclose(out.ravel(), d2.min(axis=1), rtol=0, atol=1e-15)


def test_column_sdf_of_a_step_matches_the_geometry():
    # Column tops 0.02 m for i < 5, 0 beyond (cells of 1 cm): beside the step, the top
    # corner of the last high column is nearer than the voxel's own top.
    top = np.zeros((10, 4))
    top[:5] = 0.02
    sdf = _column_sdf(top, 0.0, 0.01, 6)
    assert sdf[2, 1, 4] == pytest.approx(0.02)  # 2 cm above the high top
    assert sdf[8, 1, 2] == pytest.approx(0.02)  # 2 cm above its own top, far from the step
    assert sdf[5, 1, 3] == pytest.approx(np.hypot(0.01, 0.01), abs=1e-7)
    assert sdf[2, 1, 0] == pytest.approx(-0.02)  # 2 cm below the high top
    assert sdf[4, 1, 1] == pytest.approx(-0.01)  # beside the step: its own top is nearer


@pytest.fixture(scope="module")
def fields_d():
    mold = builtin("D")
    return mold, mold.distance_field(method="height_field"), mold.distance_field(method="voxels")


def test_builtin_molds_keep_the_voxel_transform(fields_d):
    mold, _, dense = fields_d
    assert mold.distance_field() is dense


def test_height_field_distance_equals_the_voxel_one_near_the_surface(fields_d):
    _, hf, dense = fields_d
    assert hf.shape == dense.shape
    np.testing.assert_array_equal(hf.origin, dense.origin)
    # Where both took the exact distance (within 3 voxels by both), they agree.
    both = (np.abs(dense.sdf) < 2.0 * dense.resolution) & (np.abs(hf.sdf) < 2.0 * hf.resolution)
    assert both.sum() > 10_000
    np.testing.assert_allclose(hf.sdf[both], dense.sdf[both], atol=1e-6)
    # Elsewhere within a voxel of each other (each is within half a voxel or so of the truth).
    assert np.abs(hf.sdf - dense.sdf).max() <= dense.resolution + 1e-6
    assert np.array_equal(np.sign(hf.sdf[np.abs(dense.sdf) > 0.01]),
                          np.sign(dense.sdf[np.abs(dense.sdf) > 0.01]))  # fmt: skip


def test_height_field_distance_is_close_to_the_exact_one(fields_d):
    mold, hf, dense = fields_d
    exact = mold._signed_distance_fn(0.0025)
    rng = np.random.default_rng(2)
    idx = np.stack([rng.integers(0, n, 20_000) for n in hf.shape], axis=1)
    e = exact(hf.origin + hf.resolution * idx)
    for f in (hf, dense):
        err = np.abs(f.sdf[idx[:, 0], idx[:, 1], idx[:, 2]] - e)
        assert err.max() <= f.resolution + 1e-6
    err_hf = np.abs(hf.sdf[idx[:, 0], idx[:, 1], idx[:, 2]] - e).mean()
    err_dense = np.abs(dense.sdf[idx[:, 0], idx[:, 1], idx[:, 2]] - e).mean()
    assert err_hf < err_dense  # no half-voxel rasterisation off the surface


def test_height_field_queries_and_gradient(fields_d):
    _, hf, dense = fields_d
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-0.2, 0.2, 500), rng.uniform(-0.2, 0.2, 500),
                         rng.uniform(0.0, 0.3, 500)])  # fmt: skip
    np.testing.assert_array_equal(hf.distance(P), hf.distance_reference(P))
    np.testing.assert_allclose(hf.distance(P), dense.distance(P), atol=dense.resolution)
    g = hf.gradient(P)
    far = dense.distance(P) > 0.02
    assert (np.einsum("ij,ij->i", g[far], dense.gradient(P)[far]) > 0.9).mean() > 0.95


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="unknown distance-field method"):
        builtin("D").distance_field(method="dense")
