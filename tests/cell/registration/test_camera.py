"""Camera registration: known poses recovered, repeatable for a seed, refusals, ambiguity."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from registration_scenes import NOISE, K, down_camera, frames, mold_meshes, yaw_pose

from cell.hal.camera import DepthFrame, backproject
from cell.registration.camera import (
    CameraParams,
    Prior,
    camera_trial,
    capture_cloud,
    fuse_frames,
    random_offsets,
    register_camera,
    summarize_trials,
)
from cell.registration.errors import RegistrationError
from cell.registration.reference import reference_cloud
from plans.errors import LayupError
from plans.mold import Mold, builtin, heightfield_solid_mesh, load_mesh_mold
from plans.surface import AnalyticHeightField, Rect, Surface
from sim.camera import DepthNoise


def errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Horizontal offset error (mm) and yaw error (deg)."""
    D = np.linalg.inv(T_true) @ T_est
    return (
        1e3 * float(np.hypot(*(T_est[:2, 3] - T_true[:2, 3]))),
        abs(math.degrees(math.atan2(D[1, 0], D[0, 0]))),
    )


def cloud(mold, T_world_mold, seed=0, n=3, noise=NOISE):
    return fuse_frames(frames(mold_meshes(mold, T_world_mold), down_camera(), n, seed, noise))


@pytest.fixture(scope="module")
def mold_d():
    return builtin("D")


# --- the reference -----------------------------------------------------------------------------
def test_reference_samples_the_visible_surfaces_not_the_bottom(mold_d):
    ref = reference_cloud(mold_d, spacing_m=0.0025)
    p, n = ref.points_mold, ref.normals_mold
    assert (n[:, 2] > -0.5).all()  # no bottom face
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    # The top samples lie on the top (away from the rim, where voxels mix top and wall).
    inner = ref.top & (np.abs(p[:, :2]).max(axis=1) < 0.14)
    assert np.abs(p[inner, 2] - mold_d.height(p[inner, :2])).max() < 5e-4
    # Walls round the footprint face outward and span its height.
    wall = ~ref.top
    assert (np.abs(p[wall, :2]).max(axis=1) > 0.148).all()
    assert (np.sum(n[wall, :2] * p[wall, :2], axis=1) > 0).all()
    assert p[wall, 2].min() < 0.003
    # One sample per voxel: the top's area comes out right (0.3 m square, slopes add ~4 %).
    assert 0.09 <= ref.top_area_m2 <= 0.1


def test_reference_is_seeded(mold_d):
    a, b = reference_cloud(mold_d, seed=3), reference_cloud(mold_d, seed=3)
    assert np.array_equal(a.points_mold, b.points_mold)
    assert not np.array_equal(a.points_mold, reference_cloud(mold_d, seed=4).points_mold)


# --- fusion -----------------------------------------------------------------------------------
def test_fusion_median_beats_one_noisy_frame():
    # The bare table from 1.4 m: every point's height is its error.
    fr = frames([], down_camera(), n=5, seed=1, noise=DepthNoise(sigma_rel=0.002, dropout=0.0))
    one = fr[0].points_world[:, 2]
    fused = fuse_frames(fr)[:, 2]
    assert len(fused) == K.width * K.height
    assert np.std(fused) < 0.6 * np.std(one)
    assert abs(np.mean(fused)) < 1e-4


def test_fusion_keeps_pixels_valid_in_half_the_frames():
    depth = np.full((K.height, K.width), 1.0, np.float32)
    stack = [depth.copy() for _ in range(3)]
    stack[0][0, 0] = 0.0
    stack[1][0, 0] = 0.0  # valid once in three: dropped
    stack[0][0, 1] = 0.0  # valid twice: the median of its two depths
    stack[1][0, 1], stack[2][0, 1] = 1.1, 1.3
    stack[2][0, 2] = np.nan  # NaN is a dropout too
    fr = [DepthFrame(d, K, down_camera(), backproject(d, K)) for d in stack]
    pts = fuse_frames(fr)
    assert len(pts) == K.width * K.height - 1
    # Pixel (0, 1) is the first point now; its depth from 1.4 m is 1.2 m.
    assert pts[0, 2] == pytest.approx(1.4 - 1.2, abs=1e-6)


def test_all_dropout_frames_are_refused(mold_d):
    empty = np.zeros((K.height, K.width), np.float32)
    fr = [DepthFrame(empty, K, down_camera(), backproject(empty, K)) for _ in range(3)]
    with pytest.raises(RegistrationError, match="only 0 of about"):
        register_camera(fuse_frames(fr), mold_d, np.eye(4))


# --- recovery -----------------------------------------------------------------------------------
@pytest.mark.parametrize("x, y, yaw", [(0.04, -0.03, 8.0), (-0.05, 0.05, -10.0)])
def test_recovers_a_known_offset_on_mold_d(mold_d, x, y, yaw):
    T = yaw_pose(x, y, yaw)
    est = register_camera(cloud(mold_d, T), mold_d, np.eye(4), seed=1)
    d_mm, d_deg = errors(est.T_world_mold, T)
    assert d_mm < 1.0 and d_deg < 0.2
    assert est.fitness > 0.95 and est.rmse_m < 0.003 and est.coverage > 0.95
    assert est.second_best is None or est.second_best < est.fitness - 0.05
    assert est.time_s < 5.0


def test_recovers_a_pose_off_the_nominal_place():
    # The plan put the mold at (0.1, 0.05) turned by 30 deg: the prior is about that pose.
    mold = builtin("B")
    T_nom = yaw_pose(0.1, 0.05, 30.0)
    T = T_nom @ yaw_pose(-0.03, 0.02, 6.0)
    est = register_camera(cloud(mold, T), mold, T_nom, seed=0)
    d_mm, d_deg = errors(est.T_world_mold, T)
    assert d_mm < 1.0 and d_deg < 0.2


@pytest.mark.parametrize("name", ["sphere", "cylinder"])
def test_near_symmetric_molds_answer_right_or_refuse(name):
    # Their skins are symmetric; the square footprint's edges carry the yaw.
    mold = builtin(name)
    T = yaw_pose(0.03, -0.045, 9.0)
    try:
        est = register_camera(cloud(mold, T, seed=2), mold, np.eye(4), seed=2)
    except RegistrationError as exc:
        assert "ambiguous" in str(exc)  # the one refusal such a scene deserves
        return
    d_mm, d_deg = errors(est.T_world_mold, T)
    assert d_mm < 1.0 and d_deg < 0.2


def _bracket_stl(path):
    """An asymmetric mold in mm: a plate with an off-centre boss and a ramp on one side."""

    def fn(x, y):
        boss = 0.04 * np.exp(-(((x - 0.05) / 0.04) ** 2 + ((y + 0.03) / 0.03) ** 2))
        ramp = 0.03 * np.clip((0.12 - x) / 0.1, 0.0, 1.0) * (y > 0.03)
        z = 0.015 + boss + ramp
        return z, np.zeros_like(x), np.zeros_like(y)

    solid = AnalyticHeightField(fn)
    fp = Rect(-0.16, 0.16, -0.1, 0.1)
    shape = Mold("bracket", "test", solid, Surface(solid, fp), fp, 0.085, 0.0)
    verts, faces = heightfield_solid_mesh(shape, 0.002)
    trimesh.Trimesh(verts * 1e3, faces, process=False).export(path)
    return verts, faces


def test_recovers_a_known_offset_on_a_mesh_mold(tmp_path):
    f = tmp_path / "bracket.stl"
    verts, faces = _bracket_stl(f)
    mold = load_mesh_mold(f, units="mm")
    T = yaw_pose(-0.035, 0.025, -7.0)
    # The camera sees the object itself; the registration knows only the loaded mesh.
    pts = fuse_frames(frames([(verts, faces, T)], down_camera(), 3, 0))
    est = register_camera(pts, mold, np.eye(4), seed=0)
    d_mm, d_deg = errors(est.T_world_mold, T)
    assert d_mm < 1.5 and d_deg < 0.3


# --- reproducibility ---------------------------------------------------------------------------
def test_same_seed_gives_the_same_matrix():
    T = yaw_pose(0.02, 0.03, -5.0)
    pts = cloud(builtin("D"), T, seed=4)
    # Fresh mold objects: nothing cached from the first run helps the second.
    a = register_camera(pts, builtin("D"), np.eye(4), seed=7)
    b = register_camera(pts, builtin("D"), np.eye(4), seed=7)
    assert np.array_equal(a.T_world_mold, b.T_world_mold)
    assert (a.fitness, a.rmse_m, a.coverage) == (b.fitness, b.rmse_m, b.coverage)
    # Another seed draws other hypotheses and ICP points: the same pose to a fraction of a mm.
    c = register_camera(pts, builtin("D"), np.eye(4), seed=8)
    assert not np.array_equal(c.T_world_mold, a.T_world_mold)
    np.testing.assert_allclose(c.T_world_mold, a.T_world_mold, atol=1e-3)


# --- refusals ------------------------------------------------------------------------------------
def test_no_mold_is_refused(mold_d):
    with pytest.raises(RegistrationError, match="only .* expected surface samples"):
        register_camera(fuse_frames(frames([], down_camera())), mold_d, np.eye(4))


def test_a_mold_moved_off_the_crop_region_is_refused(mold_d):
    pts = cloud(mold_d, yaw_pose(0.33, 0.1, 0.0))
    with pytest.raises(RegistrationError) as info:
        register_camera(pts, mold_d, np.eye(4))
    assert "\n" not in str(info.value)
    assert isinstance(info.value, LayupError)


def test_a_sparse_cloud_is_refused(mold_d):
    # A camera that kept one pixel in twenty (a dirty window, a failing sensor).
    pts = cloud(mold_d, yaw_pose(0.01, 0.02, 2.0))[::20]
    with pytest.raises(RegistrationError, match="only .* expected surface samples"):
        register_camera(pts, mold_d, np.eye(4))


def test_a_half_hidden_mold_is_refused(mold_d):
    # Something between camera and mold hides all but a strip of it: what is seen fits,
    # but too little of the mold is seen to vouch for its pose.
    pts = cloud(mold_d, yaw_pose(0.01, 0.0, 2.0))
    pts = pts[pts[:, 0] < -0.03]
    with pytest.raises(RegistrationError, match="sees only"):
        register_camera(pts, mold_d, np.eye(4))


def test_a_mold_beyond_the_prior_is_refused(mold_d):
    pts = cloud(mold_d, yaw_pose(0.0, 0.0, 25.0))
    with pytest.raises(RegistrationError, match="outside the prior"):
        register_camera(pts, mold_d, np.eye(4))
    # The same scene within a wider prior is answered.
    est = register_camera(pts, mold_d, np.eye(4), prior=Prior(max_yaw_rad=math.radians(35)))
    assert errors(est.T_world_mold, yaw_pose(0.0, 0.0, 25.0))[1] < 0.2


def test_the_wrong_mold_is_refused(mold_d):
    pts = cloud(mold_d, yaw_pose(0.01, 0.0, 3.0))
    with pytest.raises(RegistrationError):
        register_camera(pts, builtin("B"), np.eye(4))


def test_a_cluttered_region_is_refused(mold_d):
    # A box as big as the mold stands beside it, inside the crop region.
    box = trimesh.creation.box((0.12, 0.2, 0.05))
    T_box = yaw_pose(0.0, 0.0, 0.0)
    T_box[:3, 3] = (0.22, 0.0, 0.025)
    meshes = mold_meshes(mold_d, np.eye(4)) + [(np.asarray(box.vertices),
                                                np.asarray(box.faces), T_box)]  # fmt: skip
    pts = fuse_frames(frames(meshes, down_camera()))
    with pytest.raises(RegistrationError, match="explains only"):
        register_camera(pts, mold_d, np.eye(4), prior=Prior(max_offset_m=0.12))


def test_a_symmetric_mold_under_a_wide_prior_is_ambiguous(mold_d):
    pts = cloud(mold_d, yaw_pose(0.02, -0.01, 5.0))
    with pytest.raises(RegistrationError, match="ambiguous"):
        register_camera(pts, mold_d, np.eye(4), prior=Prior(max_yaw_rad=math.pi))
    # Within +-15 deg only one of mold D's four look-alike poses is left.
    est = register_camera(pts, mold_d, np.eye(4))
    assert est.second_best is None or est.second_best < est.fitness - 0.05
    assert errors(est.T_world_mold, yaw_pose(0.02, -0.01, 5.0))[1] < 0.2


def test_bad_settings_are_rejected():
    with pytest.raises(ValueError):
        Prior(max_offset_m=-0.01)
    with pytest.raises(ValueError):
        fuse_frames([])


# --- benchmark helpers -------------------------------------------------------------------------
def test_trials_measure_errors_and_refusals(mold_d):
    rng = np.random.default_rng(0)
    offsets = random_offsets(2, rng)
    assert all(abs(T[0, 3]) <= 0.05 and abs(T[1, 3]) <= 0.05 for T in offsets)
    trials = [camera_trial(cloud(mold_d, T), mold_d, T, np.eye(4)) for T in offsets]
    trials.append(camera_trial(np.zeros((0, 3)), mold_d, np.eye(4), np.eye(4)))
    s = summarize_trials(trials)
    assert (s["trials"], s["answered"], s["refused"]) == (3, 2, 1)
    assert s["offset_error_mm"]["max"] < 1.0 and s["corner_error_mm"]["max"] < 1.5
    t = trials[0]
    corners = np.array([[x, y, z, 1.0] for x in (-0.15, 0.15) for y in (-0.15, 0.15)
                        for z in (0.0, 0.056)])  # fmt: skip
    miss = (corners @ t.estimate.T_world_mold.T - corners @ t.T_world_mold_true.T)[:, :3]
    assert t.corner_error_m == pytest.approx(np.linalg.norm(miss, axis=1).max(), abs=1e-9)
    assert t.offset_error_m == pytest.approx(errors(t.estimate.T_world_mold, offsets[0])[0] / 1e3)
    assert math.isnan(trials[-1].offset_error_m) and "only 0" in trials[-1].refusal


# --- through the emulated camera ----------------------------------------------------------------
@pytest.fixture(scope="module")
def emulated_d():
    from drivers.pybullet.camera import PyBulletCamera
    from sim.world import World, WorldOptions

    world = World(WorldOptions(ply=False, mold="D"))
    cam = PyBulletCamera("camera", intrinsics=K, T_world_camera=down_camera(), world=world)
    with cam:
        yield world, cam
    world.close()


def test_emulated_camera_recovers_a_known_offset(emulated_d):
    world, cam = emulated_d
    T = yaw_pose(-0.045, 0.035, 9.0)
    world.set_mold_pose(T)
    pts = capture_cloud(cam, n_frames=3)
    est = register_camera(pts, world.mold, np.eye(4), seed=0,
                          viewpoint_world=cam.T_world_camera[:3, 3])  # fmt: skip
    d_mm, d_deg = errors(est.T_world_mold, T)
    # Through the emulator's renderer and noise, as on exact images: sub-millimetre.
    assert d_mm < 1.0 and d_deg < 0.2
    assert est.time_s < 5.0


def test_emulated_camera_sees_no_mold_moved_away(emulated_d):
    world, cam = emulated_d
    world.set_mold_pose(yaw_pose(0.6, 0.45, 0.0))
    try:
        with pytest.raises(RegistrationError):
            register_camera(capture_cloud(cam), world.mold, np.eye(4))
    finally:
        world.set_mold_pose(np.eye(4))


@pytest.mark.slow
def test_emulated_cell_with_its_robots(tmp_path):
    # The whole cell of configs/sim.yaml: the arms stand round the mold, in the image.
    from pathlib import Path

    from cell.config import load_config
    from drivers.pybullet.camera import PyBulletCamera
    from drivers.pybullet.worlds import world_for_config
    from sim.world import WorldOptions

    cfg = load_config(Path(__file__).resolve().parents[3] / "configs" / "sim.yaml")
    spec = cfg.devices["camera"]
    world = world_for_config(cfg, WorldOptions(ply=False, mold="E"))
    try:
        T = yaw_pose(0.05, -0.04, -8.0)
        world.set_mold_pose(T)
        cam = PyBulletCamera("camera", intrinsics=spec.intrinsics,
                             T_world_camera=spec.T_world_device, world=world)  # fmt: skip
        with cam:
            pts = capture_cloud(cam)
        est = register_camera(pts, world.mold, np.eye(4), params=CameraParams())
        d_mm, d_deg = errors(est.T_world_mold, T)
        assert d_mm < 3.0 and d_deg < 0.3
    finally:
        world.close()
