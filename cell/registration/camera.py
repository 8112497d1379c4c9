"""Camera registration: the mold's pose on the table from fused depth frames and its CAD.

FPFH features (Open3D), a seeded numpy RANSAC confined to the plan's prior, then
point-to-plane ICP; refuses (:class:`RegistrationError`) rather than answer a pose it cannot
vouch for. Talks to the camera through ``cell.hal`` only; never to the emulator or a driver.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from cell.hal.camera import DepthCamera, DepthFrame, backproject, check_pose
from cell.registration._cloud import rot_z, transform, voxel_downsample, yaw_tilt
from cell.registration.errors import RegistrationError
from cell.registration.reference import ReferenceCloud, cached_reference
from plans.mold import Mold


@dataclass(frozen=True)
class Prior:
    """How far the mold may stand from where the plan put it (in the nominal mold frame).

    A hypothesis outside these bounds is discarded; an answer outside them is refused.

    Attributes:
        max_offset_m: Horizontal distance of the mold origin from its nominal place, m
            (the default covers offsets of +-50 mm along each axis).
        max_yaw_rad: Rotation about the vertical, rad.
        max_tilt_rad: Tilt of the mold's z axis from the table's normal, rad (the mold sits
            on the table: only a chip under it could tilt it).
        max_lift_m: Vertical offset of the mold's base from the table, m.
    """

    max_offset_m: float = 0.075
    max_yaw_rad: float = math.radians(15.0)
    max_tilt_rad: float = math.radians(2.0)
    max_lift_m: float = 0.01

    def __post_init__(self) -> None:
        for name in ("max_offset_m", "max_yaw_rad", "max_tilt_rad", "max_lift_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"prior {name} must be finite and >= 0, got {v}")

    def admits(self, T_nominal_mold: np.ndarray) -> bool:
        """Whether a pose ``T_nominal_mold`` (4x4, in the nominal frame) is inside the prior."""
        yaw, tilt = yaw_tilt(T_nominal_mold[:3, :3])
        return bool(
            np.hypot(*T_nominal_mold[:2, 3]) <= self.max_offset_m
            and abs(yaw) <= self.max_yaw_rad
            and tilt <= self.max_tilt_rad
            and abs(T_nominal_mold[2, 3]) <= self.max_lift_m
        )


@dataclass(frozen=True)
class CameraParams:
    """Settings of the camera registration (lengths in m).

    Attributes:
        table_z_m: Height of the table top in the world; None: the nominal mold's base (the
            plan puts the mold on the table). The table is horizontal.
        table_clearance_m: Points this close to the table (or below it) are table.
        crop_margin_m: How much the crop region exceeds the footprint grown by the prior.
        region_half_m: Half extents ``(x, y)`` of the crop region about the nominal mold
            origin, in the nominal frame; None: the footprint turned through the prior's yaw
            range, grown by its offset and ``crop_margin_m``.
        feature_points: How many voxels of the mold's top the features and RANSAC work on:
            the feature voxel is the edge that divides the top's area into this many
            (4-12 mm for the built-in molds), so that time does not grow with the mold.
        icp_voxel_m: Voxel edge of the scene for ICP and scoring.
        normal_radius: Neighbourhood radius of the feature normals, in feature voxels.
        feature_radius: Neighbourhood radius of the FPFH features, in feature voxels.
        feature_neighbours: Reference points matched to each scene point in feature space.
        n_hypotheses: RANSAC draws (each three correspondences).
        n_refine: Distinct RANSAC hypotheses refined by ICP (plus the nominal pose).
        icp_points: Scene points used for ICP and scoring (a seeded subsample when there
            are more).
        inlier_m: A scene point within this of the reference is explained by it.
        min_points: Fewest scene voxels (of the feature voxel) worth registering.
        min_fitness: Least fraction of the cropped scene explained by the answer.
        min_coverage: Least fraction of the mold's top, where it lies in the crop region,
            seen by the camera under the answer.
        max_rmse_m: Largest point-to-plane RMS residual of the explained points.
        ambiguity_margin: A distinct pose whose fitness is within this of the best's makes
            the answer ambiguous. Look-alike poses of a symmetric mold (D turned 90 deg, A
            or the cylinder turned 180 deg) score within 0.005 of each other, while a pose
            5 mm off scores 0.005-0.07 below the truth: 0.05 refuses every look-alike and
            any local optimum that ICP leaves distinct but nearly as good.
        distinct_m: Poses differing by more than this at any point of the mold's footprint
            are distinct.
    """

    table_z_m: float | None = None
    table_clearance_m: float = 0.005
    crop_margin_m: float = 0.03
    region_half_m: tuple[float, float] | None = None
    feature_points: int = 4000
    icp_voxel_m: float = 0.003
    normal_radius: float = 2.5
    feature_radius: float = 5.0
    feature_neighbours: int = 3
    n_hypotheses: int = 20_000
    n_refine: int = 6
    icp_points: int = 3000
    inlier_m: float = 0.005
    min_points: int = 200
    min_fitness: float = 0.85
    min_coverage: float = 0.6
    max_rmse_m: float = 0.003
    ambiguity_margin: float = 0.05
    distinct_m: float = 0.005


@dataclass(frozen=True, eq=False)
class CameraEstimate:
    """The mold's pose measured by the camera.

    Attributes:
        T_world_mold: Pose of the mold frame in the world, 4x4.
        fitness: Fraction of the cropped scene points within ``inlier_m`` of the mold.
        rmse_m: Point-to-plane RMS residual of those points, m.
        coverage: Fraction of the mold's top (inside the crop region) the camera saw.
        n_points: Scene points scored (voxels of ``icp_voxel_m``, subsampled).
        second_best: Fitness of the best distinct pose inside the prior, or None if every
            refined hypothesis converged to this one.
        time_s: Wall time of the registration, s.
        candidates: ``(T_world_mold, fitness)`` of every distinct refined pose, best first.
    """

    T_world_mold: np.ndarray
    fitness: float
    rmse_m: float
    coverage: float
    n_points: int
    second_best: float | None
    time_s: float
    candidates: tuple[tuple[np.ndarray, float], ...] = field(default=(), repr=False)


# --- capture ---------------------------------------------------------------------------------
def fuse_frames(frames: list[DepthFrame] | tuple[DepthFrame, ...]) -> np.ndarray:
    """One world-frame cloud from several frames of a still camera.

    Per pixel, the median of the frames' valid depths (finite, > 0), kept where the pixel
    was valid in at least half the frames; back-projected and mapped to the world.

    Returns:
        Points in the world frame, m, shape (N, 3).

    Raises:
        ValueError: No frames, or frames from different poses or intrinsics.
    """
    if not frames:
        raise ValueError("fuse_frames needs at least one frame")
    first = frames[0]
    for f in frames[1:]:
        if f.intrinsics != first.intrinsics or not np.array_equal(
            f.T_world_camera, first.T_world_camera
        ):
            raise ValueError("fuse_frames needs frames of one camera that did not move")
    depth = np.stack([np.asarray(f.depth_m, dtype=np.float32) for f in frames])
    valid = np.isfinite(depth) & (depth > 0)
    enough = 2 * valid.sum(axis=0) >= len(frames)
    depth = np.where(valid, depth, np.float32(np.nan))
    fused = np.zeros(depth.shape[1:], np.float32)
    if enough.any():
        fused[enough] = np.nanmedian(depth[:, enough], axis=0)
    pts = backproject(fused, first.intrinsics)
    return transform(np.asarray(first.T_world_camera), pts)


def capture_cloud(camera: DepthCamera, n_frames: int = 3) -> np.ndarray:
    """Capture ``n_frames`` frames from an active camera and fuse them (:func:`fuse_frames`).

    Returns:
        Points in the world frame, m, shape (N, 3).
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    return fuse_frames([camera.capture() for _ in range(n_frames)])


# --- registration ----------------------------------------------------------------------------
def register_camera(
    points_world: np.ndarray,
    mold: Mold,
    T_world_mold_nominal: np.ndarray,
    prior: Prior = Prior(),
    seed: int = 0,
    *,
    params: CameraParams = CameraParams(),
    viewpoint_world: np.ndarray | None = None,
) -> CameraEstimate:
    """Measure the mold's pose from a depth cloud of the cell.

    Frames: ``world`` (the cell's), ``nominal`` (the mold frame where the plan put it,
    ``T_world_mold_nominal``) and ``mold`` (where the mold really is). The work is done in
    the nominal frame, where the prior is a bound on the size of ``T_nominal_mold``.

    Steps: crop the cloud to the region the prior allows above the table; voxelise; FPFH
    features against those of the reference's top skin; RANSAC (below); point-to-plane ICP of
    the best distinct hypotheses and of the nominal pose against the whole reference (top,
    flange, walls); the answer is the refined pose explaining most of the scene.

    **RANSAC.** Correspondences are each scene point's ``feature_neighbours`` nearest
    reference points in FPFH space that the prior allows (height kept within the lift and
    tilt, distance from the vertical axis within the offset). A hypothesis comes from three
    correspondences with consistent edge lengths and height offsets: the mold stands on the
    table, so it has four degrees of freedom (horizontal translation and yaw by a 2-D
    Kabsch fit, height by the mean offset); tilt is left to ICP and checked after it.
    Hypotheses outside the prior are discarded; the rest are scored by the correspondences
    they explain, then by the scene points they explain.

    **Reproducibility.** Every random draw comes from ``numpy.random.default_rng(seed)``;
    RANSAC and ICP are numpy (single-threaded, fixed order); Open3D is used only for normals
    and FPFH, which are computed point by point (no random draw, no reduction across
    threads). The same inputs and seed give the same matrix, bit for bit. (Open3D's own RANSAC
    is not repeatable when multi-threaded, and its ICP sums across threads.)

    **Ambiguity.** Refined poses closer than ``distinct_m`` at every footprint corner merge.
    If the best distinct other pose inside the prior explains nearly as much of the scene
    (fitness within ``ambiguity_margin``), the scene cannot tell them apart: refused.

    Args:
        points_world: Depth cloud in the world frame, m, shape (N, 3) (e.g.
            :func:`capture_cloud`); non-finite rows are ignored.
        mold: The mold the plan was made for.
        T_world_mold_nominal: Where the plan put the mold, 4x4.
        prior: How far from there it may be.
        seed: Seed of every random draw.
        params: Settings.
        viewpoint_world: The camera's position in the world (normals face it); None: 1 m
            above the nominal mold's top.

    Returns:
        The estimate.

    Raises:
        RegistrationError: Too few points in the crop region, low fitness or coverage, high
            residual, a pose outside the prior, or an ambiguous scene.
    """
    t_start = time.perf_counter()
    T_wn = check_pose("T_world_mold_nominal", T_world_mold_nominal)
    T_nw = np.linalg.inv(T_wn)
    ref = cached_reference(mold)
    pts = np.asarray(points_world, dtype=float).reshape(-1, 3)
    pts = transform(T_nw, pts[np.isfinite(pts).all(axis=1)])
    half = _region_half(mold, prior, params)
    table_z = 0.0 if params.table_z_m is None else params.table_z_m - T_wn[2, 3]
    top_z = mold.height_m + prior.max_lift_m + params.crop_margin_m
    crop = (
        (np.abs(pts[:, 0]) <= half[0])
        & (np.abs(pts[:, 1]) <= half[1])
        & (pts[:, 2] > table_z + params.table_clearance_m)
        & (pts[:, 2] <= table_z + top_z)
    )
    region = f"{2e3 * half[0]:.0f} x {2e3 * half[1]:.0f} mm about the nominal mold"
    (scene,) = voxel_downsample(pts[crop], params.icp_voxel_m)
    scene, edge = _clean_edges(scene, params.icp_voxel_m)
    voxel = feature_voxel(ref, params)
    (scene_feat,) = voxel_downsample(scene, voxel)
    expected = ref.top_area_m2 / voxel**2
    if len(scene_feat) < max(params.min_points, 0.3 * expected):
        raise RegistrationError(
            f"camera registration: only {len(scene_feat)} of about {expected:.0f} expected "
            f"surface samples above the table in the {region}: check that the mold is on the "
            "table under the camera and the camera's view is clear"
        )
    if viewpoint_world is None:
        view = np.array([0.0, 0.0, mold.height_m + 1.0])
    else:
        view = transform(T_nw, np.asarray(viewpoint_world, dtype=float).reshape(1, 3))[0]

    rng = np.random.default_rng(seed)
    ref_feat_pts, ref_feat = _reference_features(mold, ref, voxel, params)
    scene_fpfh = _fpfh(scene_feat, view, voxel, params)
    hyps = _ransac(scene_feat, scene_fpfh, ref_feat_pts, ref_feat, mold, prior, voxel, params,
                   rng)  # fmt: skip
    # The nominal pose starts ICP too: it costs one refinement and helps a featureless mold.
    starts = [np.eye(4), *hyps]

    trees = _reference_trees(ref)
    icp_src = Cloud(_subsample(scene[~edge], params.icp_points, rng),
                    _subsample(scene[edge], params.icp_points // 2, rng))  # fmt: skip
    scored = Cloud(_subsample(scene[~edge], 3 * params.icp_points, rng), scene[edge])
    corners = _footprint_corners(mold)
    gates = (4 * voxel, 2 * voxel, 2 * params.inlier_m)
    coarse: list[np.ndarray] = []
    refined: list[tuple[np.ndarray, float, float]] = []
    for H in starts:
        H = _icp(icp_src, ref, trees, H, gates[:2], params)
        # A start that the coarse stages bring to where an earlier one went ends there too.
        if any(_spread(H, C, corners) <= params.distinct_m for C in coarse):
            continue
        coarse.append(H)
        H = _icp(icp_src, ref, trees, H, gates[2:], params)
        fit, rmse = _score(scored, ref, trees, H, params.inlier_m)
        refined.append((H, fit, rmse))
    refined.sort(key=lambda c: (-c[1], c[2]))
    distinct: list[tuple[np.ndarray, float, float]] = []
    for c in refined:
        if all(_spread(c[0], d[0], corners) > params.distinct_m for d in distinct):
            distinct.append(c)
    inside = [c for c in distinct if prior.admits(c[0])]
    candidates = tuple((T_wn @ c[0], c[1]) for c in distinct)
    if not inside:
        H, fit, _ = distinct[0]
        off, yaw, tilt = _describe(H)
        raise RegistrationError(
            f"camera registration: the best fit (fitness {fit:.2f}) puts the mold {off} from "
            f"nominal, yawed {yaw} and tilted {tilt}, outside the prior: place the mold "
            "within it or widen the prior"
        )
    H, fit, rmse = inside[0]
    if inside[0] is not distinct[0] and distinct[0][1] > fit + params.ambiguity_margin:
        raise RegistrationError(
            f"camera registration: the scene fits the mold better outside the prior "
            f"(fitness {distinct[0][1]:.2f} against {fit:.2f} inside): place the mold where "
            "the plan puts it or widen the prior"
        )
    second = inside[1][1] if len(inside) > 1 else None
    if fit < params.min_fitness:
        raise RegistrationError(
            f"camera registration: the mold explains only {100 * fit:.0f} % of the points in "
            f"the {region} (need {100 * params.min_fitness:.0f} %): check that the job's mold "
            "is the one on the table, where the plan puts it, with the table round it clear"
        )
    if rmse > params.max_rmse_m:
        raise RegistrationError(
            f"camera registration: residual {1e3 * rmse:.1f} mm RMS exceeds "
            f"{1e3 * params.max_rmse_m:.1f} mm: check the mold (is it the job's?) and the "
            "camera's calibration"
        )
    coverage = _coverage(scene, ref, H, half, table_z, params)
    if coverage < params.min_coverage:
        raise RegistrationError(
            f"camera registration: the camera sees only {100 * coverage:.0f} % of the mold's "
            f"top in the {region} (need {100 * params.min_coverage:.0f} %): move the mold "
            "under the camera or clear its view"
        )
    if second is not None and second >= fit - params.ambiguity_margin:
        off, yaw, _ = _describe(np.linalg.inv(H) @ inside[1][0])
        raise RegistrationError(
            f"camera registration is ambiguous: a second pose {off} and {yaw} away fits "
            f"nearly as well (fitness {second:.2f} against {fit:.2f}): narrow the prior "
            "(a symmetric mold looks the same turned) or place the mold closer to nominal"
        )
    return CameraEstimate(
        T_world_mold=T_wn @ H,
        fitness=fit,
        rmse_m=rmse,
        coverage=coverage,
        n_points=scored.size,
        second_best=second,
        time_s=time.perf_counter() - t_start,
        candidates=candidates,
    )


# --- the steps -------------------------------------------------------------------------------
def _region_half(mold: Mold, prior: Prior, params: CameraParams) -> np.ndarray:
    """Half extents (x, y) of the crop region in the nominal frame, m."""
    if params.region_half_m is not None:
        return np.asarray(params.region_half_m, dtype=float)
    fp = mold.footprint
    c = np.array([[fp.u_min, fp.v_min], [fp.u_max, fp.v_min], [fp.u_max, fp.v_max],
                  [fp.u_min, fp.v_max]])  # fmt: skip
    yaw_max = min(prior.max_yaw_rad, math.pi)
    yaws = np.linspace(-yaw_max, yaw_max, 61)
    cos, sin = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    x = cos * c[:, 0] - sin * c[:, 1]
    y = sin * c[:, 0] + cos * c[:, 1]
    grow = prior.max_offset_m + params.crop_margin_m
    return np.array([np.abs(x).max() + grow, np.abs(y).max() + grow])


def _footprint_corners(mold: Mold) -> np.ndarray:
    """Corners of the mold's bounding box, mold frame, m, (8, 3)."""
    fp = mold.footprint
    return np.array([[x, y, z] for x in (fp.u_min, fp.u_max) for y in (fp.v_min, fp.v_max)
                     for z in (0.0, mold.height_m)])  # fmt: skip


def _spread(A: np.ndarray, B: np.ndarray, corners: np.ndarray) -> float:
    """Largest distance between the corners placed by two poses, m."""
    return float(np.linalg.norm(transform(A, corners) - transform(B, corners), axis=1).max())


def _describe(H: np.ndarray) -> tuple[str, str, str]:
    yaw, tilt = yaw_tilt(H[:3, :3])
    return (
        f"{1e3 * float(np.hypot(*H[:2, 3])):.0f} mm",
        f"{math.degrees(yaw):.1f} deg",
        f"{math.degrees(tilt):.1f} deg",
    )


def feature_voxel(ref: ReferenceCloud, params: CameraParams) -> float:
    """Voxel edge for features and RANSAC: the mold's top in ``feature_points`` voxels, m."""
    return float(np.clip(math.sqrt(ref.top_area_m2 / params.feature_points), 0.004, 0.015))


def _subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.sort(rng.choice(len(points), n, replace=False))]


def _fpfh(
    points: np.ndarray, view: np.ndarray, voxel: float, params: CameraParams
) -> np.ndarray:
    """FPFH features (n, 33) of a cloud, normals estimated and turned towards ``view``."""
    import open3d as o3d  # deferred: heavy, and only the registration needs it

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(params.normal_radius * voxel, 30))
    pcd.orient_normals_towards_camera_location(view)
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(params.feature_radius * voxel, 100)
    )
    return np.asarray(feat.data).T.copy()


_feature_cache: dict[tuple, tuple[ReferenceCloud, np.ndarray, np.ndarray]] = {}
_tree_cache: dict[int, tuple[ReferenceCloud, tuple[cKDTree, cKDTree, np.ndarray]]] = {}


def _reference_features(
    mold: Mold, ref: ReferenceCloud, voxel: float, params: CameraParams
) -> tuple[np.ndarray, np.ndarray]:
    """The reference's top skin voxelised like the scene, and its FPFH features.

    Only the top: the camera sees the walls edge-on at best, and features of an edge with
    its wall would not match those of the same edge seen from above.
    """
    key = (id(ref), voxel, params.normal_radius, params.feature_radius)
    hit = _feature_cache.get(key)
    if hit is not None and hit[0] is ref:
        return hit[1], hit[2]
    (pts,) = voxel_downsample(ref.points_mold[ref.top], voxel)
    feat = _fpfh(pts, np.array([0.0, 0.0, mold.height_m + 1.0]), voxel, params)
    if len(_feature_cache) > 16:
        _feature_cache.clear()
    _feature_cache[key] = (ref, pts, feat)
    return pts, feat


def _reference_trees(ref: ReferenceCloud) -> tuple[cKDTree, cKDTree, np.ndarray]:
    """KD-trees of the whole reference and of its walls, and the walls' indices."""
    hit = _tree_cache.get(id(ref))
    if hit is not None and hit[0] is ref:
        return hit[1]
    walls = np.flatnonzero(~ref.top)
    trees = (cKDTree(ref.points_mold), cKDTree(ref.points_mold[walls]), walls)
    if len(_tree_cache) > 16:
        _tree_cache.clear()
    _tree_cache[id(ref)] = (ref, trees)
    return trees


def _ransac(
    scene: np.ndarray,
    scene_feat: np.ndarray,
    ref_pts: np.ndarray,
    ref_feat: np.ndarray,
    mold: Mold,
    prior: Prior,
    v: float,
    params: CameraParams,
    rng: np.random.Generator,
) -> list[np.ndarray]:
    """Distinct 4-DOF hypotheses ``T_nominal_mold`` (4x4) inside the prior, best first.

    ``v`` is the feature voxel edge, m; tolerances are in voxels.
    """
    k = min(params.feature_neighbours, len(ref_pts))
    _, nn = cKDTree(ref_feat).query(scene_feat, k=k)
    nn = nn.reshape(len(scene), k)
    si = np.repeat(np.arange(len(scene)), k)
    ri = nn.reshape(-1)
    s, r = scene[si], ref_pts[ri]
    # What the prior allows a single correspondence: the mold's points keep their height
    # (to the lift and the tilt over the mold's reach) and their distance from the vertical
    # axis through the origin (to the offset).
    reach = float(np.hypot(*np.abs(_footprint_corners(mold)[:, :2]).max(axis=0)))
    dz_tol = prior.max_lift_m + math.sin(prior.max_tilt_rad) * reach + 2 * v
    rs, rr = np.hypot(s[:, 0], s[:, 1]), np.hypot(r[:, 0], r[:, 1])
    ok = (np.abs(s[:, 2] - r[:, 2]) <= dz_tol) & (np.abs(rs - rr) <= prior.max_offset_m + 2 * v)
    if prior.max_yaw_rad < math.pi:
        far = rr > prior.max_offset_m + 2 * v
        dang = np.angle(np.exp(1j * (np.arctan2(s[:, 1], s[:, 0]) - np.arctan2(r[:, 1], r[:, 0]))))
        lim = prior.max_yaw_rad + np.arcsin(
            np.clip((prior.max_offset_m + 2 * v) / np.maximum(rr, 1e-9), 0.0, 1.0)
        )
        ok &= ~far | (np.abs(dang) <= lim)
    s, r = s[ok], r[ok]
    if len(s) < 3:
        return []
    n = params.n_hypotheses
    idx = rng.integers(0, len(s), size=(n, 3))
    S, R = s[idx], r[idx]  # (n, 3, 3): hypothesis, correspondence, xyz
    # Rigid motions keep edge lengths; a thin triangle fixes yaw poorly.
    e = [(0, 1), (1, 2), (2, 0)]
    ds = np.stack([np.linalg.norm(S[:, a] - S[:, b], axis=1) for a, b in e], axis=1)
    dr = np.stack([np.linalg.norm(R[:, a] - R[:, b], axis=1) for a, b in e], axis=1)
    dzs = S[:, :, 2] - R[:, :, 2]
    good = (
        (np.abs(ds - dr) <= 0.05 * dr + 2 * v).all(axis=1)
        & (dr.min(axis=1) >= 6 * v)
        & (np.ptp(dzs, axis=1) <= 2 * math.sin(prior.max_tilt_rad) * reach + 2 * v)
    )
    S, R, dzs = S[good], R[good], dzs[good]
    if len(S) == 0:
        return []
    # 2-D Kabsch on the horizontal components: s = Rz(yaw) r + t.
    Sc, Rc = S[:, :, :2].mean(axis=1), R[:, :, :2].mean(axis=1)
    a, b = S[:, :, :2] - Sc[:, None], R[:, :, :2] - Rc[:, None]
    sxx = np.sum(b[:, :, 0] * a[:, :, 0] + b[:, :, 1] * a[:, :, 1], axis=1)
    sxy = np.sum(b[:, :, 0] * a[:, :, 1] - b[:, :, 1] * a[:, :, 0], axis=1)
    yaw = np.arctan2(sxy, sxx)
    c, sn = np.cos(yaw), np.sin(yaw)
    t = np.empty((len(S), 3))
    t[:, 0] = Sc[:, 0] - (c * Rc[:, 0] - sn * Rc[:, 1])
    t[:, 1] = Sc[:, 1] - (sn * Rc[:, 0] + c * Rc[:, 1])
    t[:, 2] = dzs.mean(axis=1)
    keep = (
        (np.hypot(t[:, 0], t[:, 1]) <= prior.max_offset_m)
        & (np.abs(yaw) <= prior.max_yaw_rad)
        & (np.abs(t[:, 2]) <= dz_tol)
    )
    yaw, t = yaw[keep], t[keep]
    if len(yaw) == 0:
        return []
    # Score 1: correspondences explained (a fixed subsample of them, in chunks).
    if len(s) > 2000:
        pick = np.sort(rng.choice(len(s), 2000, replace=False))
        s, r = s[pick], r[pick]
    votes = np.zeros(len(yaw), dtype=np.int64)
    thr2 = (2.0 * v) ** 2
    for lo in range(0, len(yaw), 256):
        sl = slice(lo, lo + 256)
        cy, sy = np.cos(yaw[sl])[:, None], np.sin(yaw[sl])[:, None]
        px = cy * r[:, 0] - sy * r[:, 1] + t[sl, 0:1] - s[:, 0]
        py = sy * r[:, 0] + cy * r[:, 1] + t[sl, 1:2] - s[:, 1]
        pz = r[:, 2] + t[sl, 2:3] - s[:, 2]
        votes[sl] = np.count_nonzero(px * px + py * py + pz * pz <= thr2, axis=1)
    order = np.argsort(-votes, kind="stable")[:60]
    # Score 2: scene points explained, on a fixed subsample.
    tree = cKDTree(ref_pts)
    sub = scene if len(scene) <= 800 else scene[:: int(math.ceil(len(scene) / 800))]
    Hs = []
    for i in order:
        H = np.eye(4)
        H[:3, :3] = rot_z(yaw[i])
        H[:3, 3] = t[i]
        Hs.append(H)
    fits = np.array([_fraction_within(tree, transform(np.linalg.inv(H), sub), 2 * v) for H in Hs])
    corners = _footprint_corners(mold)
    out: list[np.ndarray] = []
    for j in np.argsort(-fits, kind="stable"):
        if all(_spread(Hs[j], H, corners) > 4 * v for H in out):
            out.append(Hs[j])
        if len(out) == params.n_refine:
            break
    return out


def _fraction_within(tree: cKDTree, q: np.ndarray, d: float) -> float:
    dist, _ = tree.query(q, distance_upper_bound=d)
    return float(np.mean(np.isfinite(dist)))


@dataclass(frozen=True)
class Cloud:
    """A scene cloud split into surface points and edge points (nominal frame, m)."""

    surface: np.ndarray
    edge: np.ndarray

    @property
    def size(self) -> int:
        """Number of points."""
        return len(self.surface) + len(self.edge)


def _clean_edges(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Drop isolated points, and find the edges of the cloud seen from above.

    Isolated: fewer than 3 others within two voxels. A table pixel whose noise lifts it over
    the cut stands alone (its neighbours stayed below); next to the mold's rim it would
    otherwise pose as its edge.

    Edge: a point whose neighbours (within three voxels in 3-D) lie off to one side of it
    in the horizontal is on the rim of what the camera saw: the mold's outline against the
    table, or the top of a step. These carry the yaw of a mold whose skin is smooth (a
    spherical cap, a pillow): they are matched to the reference's walls.

    Returns:
        ``(points (m, 3), edge mask (m,))``.
    """
    if len(points) < 13:
        return points, np.zeros(len(points), dtype=bool)
    r = 3.0 * voxel
    d, j = cKDTree(points).query(points, k=13, distance_upper_bound=r)
    keep = d[:, 3] <= 2.0 * voxel
    m = np.isfinite(d[:, 1:])
    nb = points[np.where(m, j[:, 1:], 0)][:, :, :2]
    cnt = m.sum(axis=1)
    centroid = np.sum(nb * m[:, :, None], axis=1) / np.maximum(cnt, 1)[:, None]
    shift = np.linalg.norm(centroid - points[:, :2], axis=1)
    edge = (shift > 0.25 * r) & (cnt >= 3)
    return points[keep], edge[keep]


def _matches(
    cloud: Cloud, ref: ReferenceCloud, trees: tuple, G: np.ndarray, gate: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Scene points in the mold frame (by ``G = T_mold_nominal``) with their matches.

    Surface points match the nearest reference sample, edge points the nearest wall sample,
    within ``gate``. Returns ``(q (m, 3), r (m, 3), n (m, 3), n_edge_matched)``.
    """
    tree, wall_tree, walls = trees
    qs = transform(G, cloud.surface)
    ds, js = tree.query(qs, distance_upper_bound=gate)
    ms = np.isfinite(ds)
    qe = transform(G, cloud.edge)
    if len(qe) and len(walls):
        de, je = wall_tree.query(qe, distance_upper_bound=gate)
        me = np.isfinite(de)
        je = walls[je[me]]
    else:
        me, je = np.zeros(len(qe), dtype=bool), np.zeros(0, dtype=int)
    j = np.concatenate([js[ms], je])
    q = np.concatenate([qs[ms], qe[me]])
    return q, ref.points_mold[j], ref.normals_mold[j], int(me.sum())


def _icp(
    cloud: Cloud,
    ref: ReferenceCloud,
    trees: tuple,
    H: np.ndarray,
    gates: tuple[float, ...],
    params: CameraParams,
) -> np.ndarray:
    """Point-to-plane ICP (Gauss-Newton, numpy): refine ``H = T_nominal_mold``.

    The scene (nominal frame) is brought into the mold frame by ``H^-1``; surface points are
    matched to the nearest reference samples and edge points to the nearest wall samples;
    the residual is the distance to their tangent planes (a wall's is vertical, so edges
    pull sideways where the skin is too smooth to). One stage per correspondence distance
    in ``gates`` (m), up to 15 iterations each; a stage ends when a step moves the mold by
    less than a hundredth of its gate (0.1 mm at a 10 mm gate) and turns it less than that
    over a metre.
    """
    G = np.linalg.inv(H)  # T_mold_nominal
    for gate in gates:
        tol = 0.01 * gate
        for _ in range(15):
            q, r, n, _ = _matches(cloud, ref, trees, G, gate)
            if len(q) < 6:
                return np.linalg.inv(G)
            e = np.sum((q - r) * n, axis=1)
            J = np.hstack([np.cross(q, n), n])  # d e / d (omega, dt)
            # Huber weights at the noise level: a stray point pulls no harder than a good one.
            w = np.minimum(1.0, params.inlier_m / 2 / np.maximum(np.abs(e), 1e-12))
            A = J.T @ (J * w[:, None])
            g = J.T @ (w * e)
            try:
                x = -np.linalg.solve(A + 1e-9 * np.eye(6), g)
            except np.linalg.LinAlgError:
                return np.linalg.inv(G)
            dT = np.eye(4)
            dT[:3, :3] = _exp_so3(x[:3])
            dT[:3, 3] = x[3:]
            G = dT @ G
            if np.linalg.norm(x[:3]) < tol and np.linalg.norm(x[3:]) < tol:
                break
    return np.linalg.inv(G)


def _exp_so3(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * (K @ K)


def _score(
    cloud: Cloud, ref: ReferenceCloud, trees: tuple, H: np.ndarray, inlier_m: float
) -> tuple[float, float]:
    """``(fitness, point-to-plane rmse_m)`` of the scene under ``H = T_nominal_mold``.

    Fitness: the fraction of scene points explained, an edge point only by a wall.
    """
    q, r, n, _ = _matches(cloud, ref, trees, np.linalg.inv(H), inlier_m)
    if len(q) == 0:
        return 0.0, math.inf
    e = np.sum((q - r) * n, axis=1)
    return len(q) / max(cloud.size, 1), float(np.sqrt(np.mean(e * e)))


def _coverage(
    scene: np.ndarray,
    ref: ReferenceCloud,
    H: np.ndarray,
    half: np.ndarray,
    table_z: float,
    params: CameraParams,
) -> float:
    """Fraction of the reference's top (inside the crop, above the table's cut) seen."""
    top = transform(H, ref.points_mold[ref.top])
    inside = (
        (np.abs(top[:, 0]) <= half[0])
        & (np.abs(top[:, 1]) <= half[1])
        & (top[:, 2] > table_z + params.table_clearance_m + params.inlier_m)
    )
    if not inside.any():
        return 0.0
    dist, _ = cKDTree(scene).query(top[inside], distance_upper_bound=params.icp_voxel_m * 2)
    return float(np.mean(np.isfinite(dist)))


# --- benchmarking ----------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CameraTrial:
    """One registration against a known pose (for benchmarks).

    Attributes:
        T_world_mold_true: Where the mold really was, 4x4.
        estimate: The estimate, or None if refused.
        refusal: The refusal's message, or None.
        offset_error_m: Horizontal error of the mold origin, m (NaN if refused).
        yaw_error_rad: Absolute yaw error, rad (NaN if refused).
        corner_error_m: Largest error at a corner of the mold's bounding box, m (NaN if
            refused): what a tool aiming at the mold would miss by.
        time_s: Wall time of the registration, s.
    """

    T_world_mold_true: np.ndarray
    estimate: CameraEstimate | None
    refusal: str | None
    offset_error_m: float
    yaw_error_rad: float
    corner_error_m: float
    time_s: float


def random_offsets(
    n: int,
    rng: np.random.Generator,
    max_offset_m: float = 0.05,
    max_yaw_rad: float = math.radians(10.0),
) -> list[np.ndarray]:
    """``n`` random displacements ``T_nominal_mold`` (4x4) of a mold on the table.

    x and y uniform in +-``max_offset_m``, yaw in +-``max_yaw_rad``; place the mold at
    ``T_world_mold_nominal @ T``.
    """
    out = []
    for _ in range(n):
        x, y = rng.uniform(-max_offset_m, max_offset_m, 2)
        T = np.eye(4)
        T[:3, :3] = rot_z(float(rng.uniform(-max_yaw_rad, max_yaw_rad)))
        T[:2, 3] = x, y
        out.append(T)
    return out


def camera_trial(
    points_world: np.ndarray,
    mold: Mold,
    T_world_mold_true: np.ndarray,
    T_world_mold_nominal: np.ndarray,
    prior: Prior = Prior(),
    seed: int = 0,
    *,
    params: CameraParams = CameraParams(),
    viewpoint_world: np.ndarray | None = None,
) -> CameraTrial:
    """Register one cloud of a mold whose true pose is known and measure the error."""
    t0 = time.perf_counter()
    T_true = np.asarray(T_world_mold_true, dtype=float)
    try:
        est = register_camera(points_world, mold, T_world_mold_nominal, prior, seed,
                              params=params, viewpoint_world=viewpoint_world)  # fmt: skip
    except RegistrationError as exc:
        nan = math.nan
        return CameraTrial(T_true, None, str(exc), nan, nan, nan, time.perf_counter() - t0)
    D = np.linalg.inv(T_true) @ est.T_world_mold
    corners = _footprint_corners(mold)
    return CameraTrial(
        T_true,
        est,
        None,
        float(np.hypot(*(est.T_world_mold[:2, 3] - T_true[:2, 3]))),
        abs(yaw_tilt(D[:3, :3])[0]),
        _spread(est.T_world_mold, T_true, corners),
        time.perf_counter() - t0,
    )


def summarize_trials(trials: list[CameraTrial]) -> dict:
    """Median, 95th percentile and maximum of the errors (mm, deg) and times (s), refusals."""
    ok = [t for t in trials if t.estimate is not None]

    def stats(values: list[float], scale: float) -> dict:
        if not values:
            return {"median": None, "p95": None, "max": None}
        v = np.asarray(values) * scale
        return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
                "max": float(v.max())}  # fmt: skip

    return {
        "trials": len(trials),
        "answered": len(ok),
        "refused": len(trials) - len(ok),
        "refusals": sorted({t.refusal for t in trials if t.refusal is not None}),
        "offset_error_mm": stats([t.offset_error_m for t in ok], 1e3),
        "yaw_error_deg": stats([t.yaw_error_rad for t in ok], 180.0 / math.pi),
        "corner_error_mm": stats([t.corner_error_m for t in ok], 1e3),
        "time_s": stats([t.time_s for t in trials], 1.0),
    }


__all__ = [
    "CameraEstimate",
    "CameraParams",
    "CameraTrial",
    "Prior",
    "camera_trial",
    "capture_cloud",
    "feature_voxel",
    "fuse_frames",
    "random_offsets",
    "register_camera",
    "summarize_trials",
]
