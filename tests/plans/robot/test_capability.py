import dataclasses

import numpy as np
import pytest

from plans.errors import LayupError
from plans.robot.capability import (
    ArmBounds,
    CapabilityMap,
    OrientationBins,
    VoxelGrid,
    _random_rotations,
    _sample_stats,
    build_capability_map,
    load_or_build,
    sample_chunk,
)
from plans.robot.model import Iiwa14

BUILD = dict(n_samples=300_000, n_stats=100_000, voxel_m=0.1, seed=3, chunk=100_000,
             densify=100_000, fill_voxels=20, boundary_voxels=20, ik_per_voxel=2, pool="all")


@pytest.fixture(scope="module")
def robot():
    return Iiwa14()


@pytest.fixture(scope="module")
def cmap(robot):
    stages = []
    cm = build_capability_map(robot, progress=lambda s, f: stages.append(s), **BUILD)
    expected = {"sampling", "uniformity fill", "boundary", "orientation cones"}
    expected.add("edge densification")
    assert expected <= set(stages)
    return cm


def test_the_summaries_lose_no_build_sample(robot, cmap):
    # Table 4's first check: every configuration the map was built from is accepted.
    for k in range(3):
        Q = sample_chunk(robot, BUILD["n_samples"], BUILD["seed"], BUILD["chunk"], k)
        T = robot.fk_batch(Q)
        # A milliradian of slack absorbs the float32 storage of the axes (arccos turns a
        # 1e-8 rounding near an angle of 0 into 1e-4 rad).
        assert cmap.with_filter(margin_rad=1e-3).accepts(T).all()


def test_recall_on_fresh_configurations(robot, cmap):
    Q = robot.random_configurations(np.random.default_rng(123), 50_000)
    T = robot.fk_batch(Q)
    # Even a small, coarse build misses almost nothing once its summaries are pooled over
    # neighbouring voxels and directions (the full map misses none of 1e6: layup bench).
    assert cmap.accepts(T).mean() > 0.999
    assert cmap.accepts_direction(T[:, :3, 3], T[:, :3, 2]).mean() > 0.999


def test_far_and_unreached_poses_are_rejected(robot, cmap):
    rng = np.random.default_rng(5)
    T = np.tile(np.eye(4), (100, 1, 1))
    T[:, :3, :3] = _random_rotations(rng, 100)
    T[:, :3, 3] = rng.normal(size=(100, 3))
    T[:, :3, 3] *= (1.5 / np.linalg.norm(T[:, :3, 3], axis=1))[:, None]
    T[:, 2, 3] += 0.36  # 1.5 m from the shoulder: beyond the 0.95 m reach
    assert not cmap.accepts(T).any()
    # Pointing the flange straight down at full stretch above the shoulder is impossible.
    up = np.eye(4)
    up[:3, :3] = np.diag([1.0, -1.0, -1.0])
    up[:3, 3] = [0.0, 0.0, 1.28]
    assert not cmap.accepts(up)
    assert cmap.accepts(robot.fk(np.zeros(7)))  # while the stretched arm itself is in


def test_singularity_filter(robot, cmap):
    T = robot.fk_batch(robot.random_configurations(np.random.default_rng(6), 1000))
    strict = cmap.with_filter(min_manipulability=1e3)
    assert not strict.accepts(T).any()
    occupied = cmap.count > 0
    assert np.all(cmap.manipulability[occupied] > 0.0)


def test_capacity_bounds_hold_for_the_sampled_configurations(robot):
    rng = np.random.default_rng(7)
    Q = robot.random_configurations(rng, 20)
    grid = VoxelGrid.around(np.array([0.0, 0.0, 0.36]), 1.0, 0.1)
    s = _sample_stats(robot, Q, grid)
    lim = robot.limits
    for q, speed, force in zip(Q, s["speed"], s["force"], strict=True):
        Jv = robot.jacobian(q)[:3]
        for u in rng.normal(size=(10, 3)):
            u /= np.linalg.norm(u)
            # Joint rates for speed * u through the weighted pseudo-inverse stay in limits.
            W = np.diag(lim.qd_max)
            qd = W @ np.linalg.pinv(Jv @ W) @ (speed * u)
            assert np.all(np.abs(qd) <= lim.qd_max * (1 + 1e-9))
            assert np.allclose(Jv @ qd, speed * u)
            # A force of ``force`` in any direction needs torques within the limits.
            assert np.all(np.abs(Jv.T @ (force * u)) <= lim.tau_max * (1 + 1e-9))


def test_save_load_roundtrip_and_cache(robot, cmap, tmp_path):
    path = cmap.save(tmp_path / "map.npz")
    assert path.stat().st_size < 5e6
    back = CapabilityMap.load(path)
    T = robot.fk_batch(robot.random_configurations(np.random.default_rng(8), 2000))
    assert np.array_equal(back.accepts(T), cmap.accepts(T))
    assert np.array_equal(back.count, cmap.count)
    # load_or_build reads an existing cache instead of building.
    cached = load_or_build(path, robot)
    assert np.array_equal(cached.cells, cmap.cells)
    (tmp_path / "bad.npz").write_bytes(b"not a map")
    with pytest.raises(LayupError):
        CapabilityMap.load(tmp_path / "bad.npz")


def test_grid_and_bins():
    grid = VoxelGrid.around(np.zeros(3), 0.5, 0.1)
    assert grid.shape == (10, 10, 10)
    c = grid.centers(np.arange(grid.size))
    assert np.array_equal(grid.index(c), np.arange(grid.size))
    assert grid.index(np.array([[2.0, 0.0, 0.0]]))[0] == -1
    bins = OrientationBins(64, 8)
    R = _random_rotations(np.random.default_rng(9), 5000)
    cells = bins.cells(R)
    assert cells.min() >= 0 and cells.max() < bins.n_cells
    assert len(np.unique(cells)) > 0.9 * bins.n_cells  # uniform rotations fill the cells
    with pytest.raises(LayupError):
        OrientationBins(1, 1)
    with pytest.raises(LayupError):
        build_capability_map(Iiwa14(), n_samples=0)


def test_capacity_query_and_cache_location(robot, cmap, monkeypatch, tmp_path):
    from plans.robot.capability import default_cache_path

    p = robot.fk_batch(robot.random_configurations(np.random.default_rng(10), 200))[:, :3, 3]
    speed, force = cmap.capacity(np.vstack([p, [[5.0, 0.0, 0.0]]]))
    assert np.all(speed[:-1] > 0.0) and np.all(force[:-1] > 0.0)
    assert speed[-1] == 0.0 and force[-1] == 0.0  # outside the map nothing is available
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_path().parent == tmp_path / "layup"


def test_arm_bounds_accept_every_configuration_and_reject_the_impossible(robot):
    b = ArmBounds.of(robot)
    d_min, d_max = b.shell_m
    assert np.isclose(b.upper_m, 0.42) and np.isclose(b.fore_m, 0.40)
    assert np.isclose(b.wrist_offset_m, 0.126) and np.isclose(d_max, 0.82)
    T = robot.fk_batch(robot.random_configurations(np.random.default_rng(11), 200_000))
    assert b.accepts(T[:, :3, 3], T[:, :3, 2]).all()  # necessary conditions: no recall lost
    w = T[:, :3, 3] - b.wrist_offset_m * T[:, :3, 2] - b.shoulder
    d = np.linalg.norm(w, axis=1)
    assert d.min() >= d_min - 1e-9 and d.max() <= d_max + 1e-9
    down = np.array([[0.0, 0.0, -1.0]])
    # Wrist centre 0.3 m from the shoulder: inside the hole joint 4 cannot fold into.
    assert not b.accepts(b.shoulder[None] + [[0.3, 0.0, 0.126]] + 0.126 * down, down)[0]
    assert b.accepts(b.shoulder[None] + [[0.6, 0.0, 0.126]] + 0.126 * down, down)[0]
    # Stretched out along x, the flange cannot point straight back at the shoulder (joint 6).
    back = np.array([[-1.0, 0.0, 0.0]])
    assert not b.accepts(b.shoulder[None] + [[0.8 - 0.126, 0.0, 0.0]], back)[0]
    # Straight below the shoulder, stretched: joint 2 bends at most 120 degrees from up.
    assert not b.accepts(b.shoulder[None] + [[0.0, 0.0, -0.8 - 0.126]], down)[0]
    back = ArmBounds.from_json(b.to_json())
    assert np.array_equal(back.shoulder, b.shoulder) and back.shell_m == b.shell_m


def test_map_queries_apply_the_arm_bounds(robot, cmap):
    assert cmap.bounds is not None
    rng = np.random.default_rng(12)
    T = np.tile(np.eye(4), (20_000, 1, 1))
    T[:, :3, :3] = _random_rotations(rng, len(T))
    T[:, :3, 3] = rng.uniform(-0.9, 0.9, (len(T), 3)) + [0.0, 0.0, 0.36]
    inside = cmap.bounds.accepts(T[:, :3, 3], T[:, :3, 2])
    acc = cmap.accepts(T)
    assert not acc[~inside].any() and acc[inside].any()
    assert not cmap.accepts_direction(T[~inside, :3, 3], T[~inside, :3, 2]).any()
    loose = dataclasses.replace(cmap, bounds=None)
    assert loose.accepts(T)[~inside].any()  # what the voxel summaries alone overpredict


def test_dilated_edge_voxels_join_the_map(robot, cmap):
    # Voxels no sample reached but next to reached ones carry their neighbours' summaries.
    assert np.any(cmap.reachable & (cmap.count == 0))
    assert np.all(cmap.manipulability[cmap.reachable] > 0.0)


def test_shell_margin_measures_the_wrist_depth(robot, cmap):
    b = cmap.bounds
    d_min, d_max = b.shell_m
    down = np.array([[0.0, 0.0, -1.0]])
    for d in (d_min + 0.05, 0.5 * (d_min + d_max), d_max - 0.02):
        p = b.shoulder[None] + [[d, 0.0, 0.0]] + b.wrist_offset_m * down
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = p[0]
        expect = min(d - d_min, d_max - d)
        assert np.isclose(b.shell_margin(p, down)[0], expect)
        assert np.isclose(cmap.shell_margin(T[None])[0], expect)
    assert np.isinf(dataclasses.replace(cmap, bounds=None).shell_margin(np.eye(4)[None])[0])


def test_the_compiled_query_equals_the_numpy_one(robot, cmap):
    rng = np.random.default_rng(11)
    n = 200_000
    lo = cmap.grid.origin - 0.2
    hi = cmap.grid.origin + np.array(cmap.grid.shape) * cmap.grid.voxel_m + 0.2
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = rng.uniform(lo, hi, size=(n, 3))
    T[:, :3, :3] = _random_rotations(rng, n)
    # Half of them reachable for sure: flange poses of random configurations.
    T[: n // 2] = robot.fk_batch(robot.random_configurations(rng, n // 2))
    got = cmap.accepts(T)
    np.testing.assert_array_equal(got, cmap.accepts_reference(T))
    assert 0.2 < got.mean() < 0.8


def test_the_roll_octant_is_the_atan2_bin():
    from plans.robot.capability import _octant, _octant_np

    rng = np.random.default_rng(12)
    s, c = rng.normal(size=(2, 100_000))
    want = np.clip(np.floor((np.arctan2(s, c) + np.pi) / (2 * np.pi) * 8).astype(int), 0, 7)
    np.testing.assert_array_equal(_octant_np(s, c), want)
    assert all(_octant(a, b) == w for a, b, w in zip(s[:2000], c[:2000], want[:2000], strict=True))
    # On the bin edges (exact multiples of 45 degrees) both sides agree with each other.
    edges = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [1.0, -1.0], [0.0, -1.0],
                      [-1.0, -1.0], [-1.0, 0.0], [-1.0, 1.0]])  # fmt: skip
    assert [_octant(a, b) for a, b in edges] == list(_octant_np(edges[:, 0], edges[:, 1]))
