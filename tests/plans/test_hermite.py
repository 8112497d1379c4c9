"""The one cubic Hermite curve: through its knots, continuous in velocity."""

from __future__ import annotations

import numpy as np

from plans.hermite import hermite


def test_hermite_passes_its_knots_and_is_c1_across_them():
    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.1, 0.5, 6))
    q, qd = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    at, vat, _, _ = hermite(t, q, qd, t)
    np.testing.assert_allclose(at, q, atol=1e-12)
    np.testing.assert_allclose(vat, qd, atol=1e-12)
    eps = 1e-7
    for k in t[1:-1]:
        (a, b), (va, vb) = hermite(t, q, qd, [k - eps, k + eps])[:2]
        np.testing.assert_allclose(a, b, atol=1e-5)
        np.testing.assert_allclose(va, vb, atol=1e-4)
