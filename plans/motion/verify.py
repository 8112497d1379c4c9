"""Checks of a planned cell motion at 1 kHz, on what the robots will run: the knots' interpolation.

It reads only what the plan bundle holds (knots, schedule, base poses, tools, limits) plus the
mold and the drape paths, so it checks a bundle as execution will see it. It changes nothing.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from plans.motion.knots import hermite
from plans.motion.limits import MotionLimits
from plans.placement.exact import placement_spheres
from plans.robot.model import Iiwa14
from plans.robot.tools import Roller

if TYPE_CHECKING:
    from plans.distance import DistanceField
    from plans.mold import Mold


#: Sample period of the checks (s).
DT_S = 1e-3
#: A sphere moves at most this between two collision samples; the clearance must exceed it.
COLLISION_STEP_M = 0.002
#: The arm-arm check's coarse step of sphere motion (m).
COARSE_STEP_M = 0.02
#: Lever bounding any sphere's distance from any joint axis (m).
LEVER_M = 1.4
#: Points along the roller's axle at which its depth in the mold is measured.
AXLE_POINTS = 9
#: Time at the start and end of a transit during which the roller may still touch (s):
#: a lift starts, and a descent ends, on the surface.
TOUCH_S = 0.3


@dataclass(frozen=True)
class RobotCheck:
    """Figures of one robot's motion at 1 kHz (ratios to the limits; 1 is the limit).

    Attributes:
        samples: samples checked.
        range_margin_rad: smallest distance to a joint-range bound (negative: outside).
        speed_ratio: largest |qd| / qd_max.
        acc_ratio: largest |qdd| / qdd_max.
        jerk_ratio: largest |qddd| / qddd_max over the knots' cubic segments in Ruckig legs.
        mold_clearance_m: smallest sphere clearance to the mold outside rolling (m).
    """

    samples: int
    range_margin_rad: float
    speed_ratio: float
    acc_ratio: float
    jerk_ratio: float
    mold_clearance_m: float


@dataclass(frozen=True)
class RollCheck:
    """The roller's contact while rolling, at 1 kHz.

    Attributes:
        axle_error_m: largest |axle centre's distance to the surface - radius| (m).
        max_depth_m: deepest any point of the roller reaches into the mold (m; <= 0 none).
        speed_ratio: largest roller speed (contact point or axle) over the cap.
        waypoint_miss_m: largest distance from a drape-path waypoint to the rolled contact path.
        samples: samples checked.
    """

    axle_error_m: float
    max_depth_m: float
    speed_ratio: float
    waypoint_miss_m: float
    samples: int


def _intervals(schedule: list[dict], robot: str, actions: tuple[str, ...]) -> list[dict]:
    return [e for e in schedule if e["robot"] == robot and e["action"] in actions]


def _moving_subsample(Q: np.ndarray, step_m: float) -> np.ndarray:
    """Indices of rows of Q (n, 7) such that no point moves more than ``step_m`` between two."""
    if len(Q) < 2:
        return np.arange(len(Q))
    motion = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(Q, axis=0)).sum(axis=1))])
    bins = np.floor(motion * LEVER_M / step_m).astype(np.int64)
    keep = np.concatenate([[True], np.diff(bins) > 0])
    keep[-1] = True
    # The sample before each jump too, so that every interval between kept rows is short.
    keep[:-1] |= keep[1:]
    return np.flatnonzero(keep)


def check_robot(
    knots: tuple[np.ndarray, np.ndarray, np.ndarray],
    limits: MotionLimits,
    leg_windows: list[tuple[float, float]],
    spheres,
    field: DistanceField,
    T_mold_robot: np.ndarray,
    free_windows: list[tuple[float, float]],
) -> RobotCheck:
    """Limits at 1 kHz over the whole timeline, jerk in Ruckig legs, mold clearance in windows.

    ``free_windows`` are the times in which no sphere may touch the mold (everything but
    rolling, less :data:`TOUCH_S` at the ends of the draping robot's transits).
    """
    t_k, q_k, qd_k = knots
    t = np.arange(t_k[0], t_k[-1] + 0.5 * DT_S, DT_S)
    q, qd, qdd, _ = hermite(t_k, q_k, qd_k, t)
    margin = float(np.minimum(q - limits.q_min, limits.q_max - q).min())
    speed = float((np.abs(qd) / limits.qd_max).max())
    acc = float((np.abs(qdd) / limits.qdd_max).max())
    jerk = 0.0
    if leg_windows:
        mid = 0.5 * (t_k[1:] + t_k[:-1])
        inside = np.zeros(len(mid), dtype=bool)
        for a, b in leg_windows:
            inside |= (mid > a) & (mid < b)
        if inside.any():
            _, _, _, j = hermite(t_k, q_k, qd_k, mid[inside])
            jerk = float((np.abs(j) / limits.qddd_max).max())
    clearance = math.inf
    for a, b in free_windows:
        sel = (t >= a) & (t <= b)
        if not sel.any():
            continue
        Q = q[sel]
        idx = _moving_subsample(Q, COLLISION_STEP_M)
        c = spheres.clearance_batch(Q[idx], field, T_mold_robot).min(axis=1)
        clearance = min(clearance, float(c.min()))
    return RobotCheck(len(t), margin, speed, acc, jerk, clearance)


def _signed_distance(surface, p_mold: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points (n, 3) to the drapable surface (positive outside)."""
    ps = surface.to_surface(p_mold)
    foot = surface.project_surface(ps)
    n = surface.normal_surface(foot[:, 0], foot[:, 1])
    return np.einsum("ij,ij->i", ps - foot, n)


def check_rolling(
    knots: tuple[np.ndarray, np.ndarray, np.ndarray],
    roll_windows: list[tuple[int, float, float]],
    robot: Iiwa14,
    roller,
    T_mold_robot: np.ndarray,
    surface,
    paths,
    speed_cap_mps: float,
) -> RollCheck:
    """The roller on the surface at every 1 kHz sample of every stroke.

    ``roll_windows`` are ``(stroke index, t0, t1)``. The axle centre must stay one radius from
    the surface, no point of the axle closer than a radius (the roller's depth), the contact
    point (the axle centre's foot on the surface) and the axle centre no faster than the cap,
    and every waypoint of the stroke within reach of the contact path.
    """
    t_k, q_k, qd_k = knots
    r = roller.radius_m
    half = 0.5 * roller.width_m
    worst_axle = worst_depth = worst_speed = worst_miss = 0.0
    worst_depth = -math.inf
    n_samples = 0
    for k, a, b in roll_windows:
        t = np.arange(a, b + 0.5 * DT_S, DT_S)
        q, _, _, _ = hermite(t_k, q_k, qd_k, t)
        T = T_mold_robot @ robot.fk_batch(q, roller.T_flange_axle)
        centre = T[:, :3, 3]
        axis = T[:, :3, 1]
        d_c = _signed_distance(surface, centre)
        worst_axle = max(worst_axle, float(np.abs(d_c - r).max()))
        off = np.linspace(-half, half, AXLE_POINTS)
        pts = centre[:, None, :] + off[None, :, None] * axis[:, None, :]
        d_pts = _signed_distance(surface, pts.reshape(-1, 3)).reshape(len(t), -1)
        worst_depth = max(worst_depth, float((r - d_pts).max()))
        ps = surface.to_surface(centre)
        contact = surface.to_mold(surface.project_surface(ps))
        if len(t) > 1:
            v_c = np.linalg.norm(np.diff(contact, axis=0), axis=1) / DT_S
            v_a = np.linalg.norm(np.diff(centre, axis=0), axis=1) / DT_S
            worst_speed = max(worst_speed, float(np.maximum(v_c, v_a).max()) / speed_cap_mps)
        d, _ = cKDTree(contact).query(np.asarray(paths[k].positions))
        worst_miss = max(worst_miss, float(d.max()))
        n_samples += len(t)
    return RollCheck(worst_axle, worst_depth, worst_speed, worst_miss, n_samples)


def _pair_gaps(ca, ra, cb, rb) -> np.ndarray:
    """Smallest sphere-sphere gap (m) per sample between two arms' spheres (n, m, 3)."""
    lo_a, hi_a = (ca - ra[None, :, None]).min(axis=1), (ca + ra[None, :, None]).max(axis=1)
    lo_b, hi_b = (cb - rb[None, :, None]).min(axis=1), (cb + rb[None, :, None]).max(axis=1)
    gap = np.full(len(ca), np.inf)
    # The boxes' separation bounds the gap from below; only near samples need every pair.
    sep = np.maximum(0.0, np.maximum(lo_a - hi_b, lo_b - hi_a)).max(axis=1)
    near = sep < 0.05
    gap[~near] = sep[~near]
    if near.any():
        a, b = ca[near], cb[near]
        d2 = ((a * a).sum(-1)[:, :, None] + (b * b).sum(-1)[:, None, :]
              - 2.0 * a @ b.transpose(0, 2, 1))  # fmt: skip
        g = np.sqrt(np.maximum(d2, 0.0)) - ra[None, :, None] - rb[None, None, :]
        gap[near] = g.min(axis=(1, 2))
    return gap


def arm_arm_clearance(
    knots: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    models: dict[str, tuple[object, np.ndarray]],
    cycle_time_s: float,
    t0_s: float = 0.0,
) -> tuple[float, tuple[str, str, float]]:
    """Smallest sphere-sphere clearance (m) between any two arms over the whole cycle.

    Coarse to fine: the clearance is computed where the two arms together have moved
    :data:`COARSE_STEP_M` since the last sample (a sphere moves at most ``LEVER_M`` per radian
    of joint motion), and between two such samples whose clearances do not prove the
    interval clear (their sum below the motion between them) at every 1 kHz sample where
    they have moved :data:`COLLISION_STEP_M`. Returns the clearance and ``(arm, arm, time)``.
    ``t0_s`` starts the check later than 0.
    """
    names = list(knots)
    t = np.arange(t0_s, cycle_time_s + 0.5 * DT_S, DT_S)
    Q = {n: hermite(*knots[n], t)[0] for n in names}
    best, where = math.inf, ("", "", 0.0)

    def centres(n, rows):
        model, T = models[n]
        return model.centers_batch(Q[n][rows]) @ T[:3, :3].T + T[:3, 3]

    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            ra, rb = models[a][0].spheres.radii, models[b][0].spheres.radii
            both = np.concatenate([Q[a], Q[b]], axis=1)
            motion = (
                np.concatenate([[0.0], np.cumsum(np.abs(np.diff(both, axis=0)).sum(axis=1))])
                * LEVER_M
            )
            coarse = _moving_subsample(both, COARSE_STEP_M)
            g = _pair_gaps(centres(a, coarse), ra, centres(b, coarse), rb)
            rows, gaps = [coarse], [g]
            moved = np.diff(motion[coarse])
            todo = np.flatnonzero(g[:-1] + g[1:] < moved)
            for k in todo:
                lo, hi = coarse[k], coarse[k + 1]
                sub = lo + _moving_subsample(both[lo : hi + 1], COLLISION_STEP_M)
                rows.append(sub)
                gaps.append(_pair_gaps(centres(a, sub), ra, centres(b, sub), rb))
            rows_all, gaps_all = np.concatenate(rows), np.concatenate(gaps)
            j = int(np.argmin(gaps_all))
            if gaps_all[j] < best:
                best, where = float(gaps_all[j]), (a, b, float(t[rows_all[j]]))
    return best, where


def check_plan(
    bundle_knots, schedule, T_mold_robot, tools, limits, speed_cap_mps, mold: Mold, paths
):
    """Every check on a planned cell; a JSON-friendly dict of the figures (SI, ratios).

    Args:
        bundle_knots: per robot name, its knots ``(t, q, qd)``.
        schedule: the schedule entries (``roll`` entries carry their ``stroke``).
        T_mold_robot: per robot, its base in the mold frame (4, 4).
        tools: per robot, its tool (the roller for ``drape``).
        limits: the motion limits.
        speed_cap_mps: the roller speed cap (m/s).
        mold: the mold (surface and distance field).
        paths: the drape paths.
    """
    field = mold.distance_field()
    cycle = max(float(k[0][-1]) for k in bundle_knots.values())
    out: dict = {"robots": {}}
    models = {}
    for name, kn in bundle_knots.items():
        tool = tools[name]
        robot = Iiwa14(payload=tool.payload)
        spheres = placement_spheres(robot, tool)
        models[name] = (spheres, T_mold_robot[name])
        # Off the surface the roller is checked at its true radius: the planner's contact
        # spheres sit inside it (they must not report rolling as a collision).
        if isinstance(tool, Roller):
            spheres = placement_spheres(robot, dataclasses.replace(tool, contact_allowance_m=0.0))
        legs = [(e["t0_s"], e["t1_s"]) for e in schedule
                if e["robot"] == name and e["action"] != "roll"]  # fmt: skip
        if name == "drape":
            free = [(e["t0_s"] + TOUCH_S, e["t1_s"] - TOUCH_S)
                    for e in _intervals(schedule, name, ("transit",))
                    if e["t1_s"] - e["t0_s"] > 2 * TOUCH_S]  # fmt: skip
            free += [(e["t0_s"], e["t1_s"]) for e in _intervals(schedule, name, ("wait",))]
        else:
            free = [(e["t0_s"], e["t1_s"]) for e in schedule if e["robot"] == name]
        rc = check_robot(kn, limits, legs, spheres, field, T_mold_robot[name], free)
        out["robots"][name] = rc.__dict__
        if name == "drape":
            rolls = [(int(e["stroke"]), e["t0_s"], e["t1_s"])
                     for e in _intervals(schedule, name, ("roll",))]  # fmt: skip
            roll = check_rolling(kn, rolls, robot, tool, T_mold_robot[name], mold.surface,
                                 paths, speed_cap_mps)  # fmt: skip
            out["rolling"] = roll.__dict__
    gap, where = arm_arm_clearance(bundle_knots, models, cycle)
    out["arm_clearance_m"] = gap
    out["arm_clearance_at"] = {"arms": list(where[:2]), "t_s": where[2]}
    return out
