import numpy as np
import pytest

from plans.errors import InfeasibleError
from plans.motion.rrt import rrt_connect

LO, HI = -np.pi * np.ones(7), np.pi * np.ones(7)


def wall_free(a, b, n=200):
    """Free unless the segment passes x0 in (-0.5, 0.5) with |x1| < 1: a wall with gaps."""
    f = np.linspace(0, 1, n)[:, None]
    p = a + f * (b - a)
    hit = (np.abs(p[:, 0]) < 0.5) & (np.abs(p[:, 1]) < 1.0)
    return not hit.any()


def test_finds_a_way_round_a_wall_and_every_segment_is_free():
    a = np.array([-2.0, 0, 0, 0, 0, 0, 0])
    b = np.array([2.0, 0, 0, 0, 0, 0, 0])
    assert not wall_free(a, b)
    way = rrt_connect(a, b, wall_free, LO, HI, np.random.default_rng(1))
    assert np.allclose(way[0], a) and np.allclose(way[-1], b)
    assert all(wall_free(p, q) for p, q in zip(way[:-1], way[1:], strict=True))


def test_same_seed_same_way():
    a = np.array([-2.0, 0, 0, 0, 0, 0, 0])
    b = np.array([2.0, 0, 0, 0, 0, 0, 0])
    w1 = rrt_connect(a, b, wall_free, LO, HI, np.random.default_rng(7))
    w2 = rrt_connect(a, b, wall_free, LO, HI, np.random.default_rng(7))
    assert len(w1) == len(w2) and all(np.array_equal(p, q) for p, q in zip(w1, w2, strict=True))


def test_no_way_is_an_error():
    a, b = -np.ones(7), np.ones(7)
    with pytest.raises(InfeasibleError):
        rrt_connect(a, b, lambda p, q: False, LO, HI, np.random.default_rng(0), max_iterations=50)
