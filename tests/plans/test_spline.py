import numpy as np
import pytest

from plans.surface import GridHeightField


@pytest.mark.parametrize("shape", [(4, 4), (40, 61), (300, 7)])
def test_grid_height_field_matches_fitpack_bit_for_bit(shape):
    rng = np.random.default_rng(shape[0])
    w = rng.normal(0.0, 1e-2, shape)
    g = GridHeightField(0.1, -0.2, 0.01, w)
    # Inside, on the samples, at the edges and beyond them (clamped).
    u = np.concatenate([rng.uniform(0.0, 0.2 + 0.01 * shape[1], 2000), g.u, [g.u[0], g.u[-1]]])
    v = np.concatenate([rng.uniform(-0.3, 0.01 * shape[0], 2000), g.v[: len(g.u)]
                        if len(g.v) >= len(g.u) else np.resize(g.v, len(g.u)),
                        [g.v[-1], g.v[0]]])  # fmt: skip
    got = g.eval(u, v)
    uc, vc = np.clip(u, g.u[0], g.u[-1]), np.clip(v, g.v[0], g.v[-1])
    s = g._spline
    for a, b in zip(got, (s.ev(uc, vc), s.ev(uc, vc, dx=1), s.ev(uc, vc, dy=1)), strict=True):
        np.testing.assert_array_equal(a, b)
    # The samples are interpolated.
    i, j = 2, 1
    assert g.eval(np.array(g.u[i]), np.array(g.v[j]))[0] == pytest.approx(w[j, i], abs=1e-12)
