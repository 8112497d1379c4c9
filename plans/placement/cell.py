"""Placement of the whole cell: draping robot, then both grasping robots (Sec. 7.8 and beyond).

Places the draping robot on one side, each grasping robot on the side of its partition, with
base keep-outs and no arm-arm collision at any stage. It composes layers 1 and 2; it does no
IK or map queries of its own beyond the collision check between arms.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from plans.errors import InfeasibleError, LayupError
from plans.grasp.approach import PLANNING_MARGIN_M, ArmKeepout
from plans.placement.anytime import SearchResult, anytime_search, layer1_sampler
from plans.placement.exact import IK_CLEARANCE_M, ExactEvaluator, placement_spheres
from plans.placement.layer1 import FeasibleSet, Layer1
from plans.placement.tasks import (
    Task,
    drape_task,
    grasp_locations,
    grasp_task,
    placement_roller,
)
from plans.placement.types import Evaluation
from plans.robot.capability import CapabilityMap
from plans.robot.model import Iiwa14
from plans.robot.tcp_assignment import flange_poses
from plans.robot.tools import Gripper

if TYPE_CHECKING:
    from plans.distance import DistanceField
    from plans.drape.result import DrapeResult
    from plans.mold import Mold
    from plans.robot.tools import Tool


log = logging.getLogger(__name__)

# Bearings (rad) from the mold centre of each robot's side: draping robot in front (-y),
# grasp1 behind on the -x half it holds, grasp2 behind on the +x half. Behind, not level with
# the mold's centre: the draping arm sweeps the front corners, where a grasping arm standing
# level with it would reach across its path.
SIDES = {"drape": -np.pi / 2, "grasp1": np.deg2rad(145.0), "grasp2": np.deg2rad(35.0)}
# The same layout turned about the x axis: draping robot behind (+y), grasping robots in
# front, each still on the side of the half it holds. For a mold whose drape paths face +y
# (mold F's vertical face), where a draping arm in front would reach over the whole mold.
SIDES_MIRRORED = {name: -bearing for name, bearing in SIDES.items()}
# For a ply split into front (-y, grasp1) and back (+y, grasp2) halves, as the expert splits a
# ply longer along x: the grasping robot holding the half on the draping robot's side stands
# at the -x end, the other opposite the draping robot. With SIDES, mold B's grasp1 reached
# from behind over the mold to the front edge, across the draping arm rolling the seed, and
# its elbow came within 19-20 mm of it from every start. Tried after SIDES, not instead (a
# layout both B and E, the two front/back splits, end up in, with each grasping robot holding
# the ply on its own side of it).
END_SIDES = {"drape": -np.pi / 2, "grasp1": np.pi, "grasp2": np.pi / 2}
SECTOR_HALF_WIDTH = np.deg2rad(30.0)
#: Margins (m) on the arm-arm clearance with which the grasps are planned around the draping
#: arm, tried in turn. The keep-out guards the gripper and wrist only; a wider one leaves the
#: rest of a grasping arm room to pass the draping arm (mold B's cell needs 20 mm).
GRASP_PLANNING_MARGINS_M = (PLANNING_MARGIN_M, 0.02)
#: Smallest clearance (m) between the spheres of two placed arms at any stage, by default.
PLACED_ARM_CLEARANCE_M = 0.02
#: Spheres of two arms farther apart than their radii, the clearance and this are not
#: measured: they are clear, and the clearance reported is inf where nothing is nearer (m).
NEAR_SLACK_M = 0.05


def _attempt_label(attempt: tuple[dict[str, float], float | None]) -> str:
    """``drape at -90 deg, grasp1 at 145 deg, grasp2 at 35 deg, keep-out margin 5 mm``."""
    sides, margin = attempt
    where = ", ".join(
        f"{n} at {np.degrees(sides[n]):.0f} deg" for n in ("drape", "grasp1", "grasp2")
    )
    return where if margin is None else f"{where}, keep-out margin {margin * 1e3:.0f} mm"


def layouts_after(sides: dict[str, float], result: DrapeResult) -> list[dict[str, float]]:
    """The layouts to try, ``sides`` first, for the grasping robots' partition of ``result``.

    A ply split front/back (its grasping robots' grasp points centred apart along y more than
    along x) also gets :data:`END_SIDES`, with the draping robot where ``sides`` has it: the
    robot holding the half on its side at the -x end, the other opposite it.
    """
    gps = result.expert.grasp_points
    cen = [np.mean([g.position[:2] for g in gps if g.robot == r], axis=0) for r in (0, 1)]
    d = cen[1] - cen[0]
    if not abs(d[1]) > abs(d[0]):
        return [sides]
    front = "grasp1" if d[1] > 0 else "grasp2"  # the robot holding the -y half
    back = "grasp2" if front == "grasp1" else "grasp1"
    if sides["drape"] < 0:  # draping robot in front: the front half's robot at the end
        end = {"drape": sides["drape"], front: np.pi, back: np.pi / 2}
    else:
        end = {"drape": sides["drape"], back: np.pi, front: -np.pi / 2}
    return [sides, end]


def choose_sides(
    task: Task, cmap: CapabilityMap, field: DistanceField, box, seed: int = 0
) -> dict[str, float]:
    """The layout (:data:`SIDES` or :data:`SIDES_MIRRORED`) for the draping robot's task.

    The mirrored layout is taken only when its sector's best layer-1 sample has fewer
    waypoints out of reach or blocked by the arm (:func:`plans.placement.layer1.arm_clear`)
    than the default's: on mold F a draping arm in front reaches the vertical face at the
    back only through the mold. Layer 1 alone decides, in a few tenths of a second.
    """
    layer1 = Layer1(task, cmap, field=field)
    best = None
    for sides in (SIDES, SIDES_MIRRORED):
        feasible = FeasibleSet(box, sector=(sides["drape"], SECTOR_HALF_WIDTH))
        got = layer1.promising(feasible, np.random.default_rng([seed, 7]), n_keep=1, arm=True)
        key = got[0][1].key()[:2] if got else (math.inf, math.inf)
        if best is None or key < best[0]:
            best = (key, sides)
    return best[1]


@dataclass(frozen=True)
class RobotPlacement:
    """One robot's verified (or best) placement and how the search went.

    Attributes:
        name: ``drape``, ``grasp1`` or ``grasp2``.
        task: its task.
        evaluation: layer 2's evaluation of the chosen placement.
        search: the anytime search's record.
        tool: ``roller`` or ``gripper``.
    """

    name: str
    task: Task
    evaluation: Evaluation
    search: SearchResult
    tool: str

    def summary(self) -> dict:
        """JSON-friendly figures (m, degrees)."""
        s = self.search
        return self.evaluation.summary() | {
            "tool": self.tool,
            "time_to_first_s": None if s.time_to_first_s is None else round(s.time_to_first_s, 4),
            "samples_tried": s.samples_tried,
            "layer1_s": round(s.layer1_s, 4),
            "search_s": round(s.elapsed_s, 4),
        }


@dataclass(frozen=True)
class CellPlacement:
    """Placements of all three robots.

    Attributes:
        robots: ``drape``, ``grasp1``, ``grasp2`` in that order.
        min_arm_clearance_m: the arm-arm clearance that decided acceptance (m): with a grasp
            plan the smallest over every stage; without one, per stage the best grasp option's,
            minimised over stages.
        min_base_distance_m: smallest distance between two base centres (m).
        prep_s: time to build the tasks (TCP assignment, cone orientations) (s).
        dropped_locations: per grasping robot, the locations of the height band (no grasp
            plan) left out because the open jaw cannot approach them without touching the
            mold from any orientation of its cone.
        grasp: what ``grasp_planner`` returned (``(problem, plan)``), when one planned the
            grasps around the placed draping arm.
        layout: the bearings (rad) of the sectors the robots were placed in, and with a
            grasp planner ``keepout_margin_m``, the margin its keep-out had.
        retries: the layouts and margins that failed before this one (labels), in order.
    """

    robots: tuple[RobotPlacement, ...]
    min_arm_clearance_m: float
    min_base_distance_m: float
    prep_s: float
    dropped_locations: dict[str, int] = dataclasses.field(default_factory=dict)
    grasp: tuple | None = None
    layout: dict[str, float] = dataclasses.field(default_factory=dict)
    retries: tuple[str, ...] = ()

    def robot(self, name: str) -> RobotPlacement:
        """The placement of the robot called ``name``."""
        for r in self.robots:
            if r.name == name:
                return r
        raise LayupError(f"no robot '{name}'; robots: {[r.name for r in self.robots]}")

    def summary(self) -> dict:
        """The CLI's JSON: per robot figures, time to first and samples tried (draping robot)."""
        d = self.robot("drape").search
        return {
            "robots": {r.name: r.summary() for r in self.robots},
            "time_to_first_s": None if d.time_to_first_s is None else round(d.time_to_first_s, 4),
            "samples_tried": d.samples_tried,
            "samples_tried_all": sum(r.search.samples_tried for r in self.robots),
            "min_arm_clearance_m": round(self.min_arm_clearance_m, 4),
            "min_base_distance_m": round(self.min_base_distance_m, 4),
            "prep_s": round(self.prep_s, 3),
            "dropped_locations": dict(self.dropped_locations),
            "layout": {
                (f"{k[:-2]}_mm" if k.endswith("_m") else f"{k}_bearing_deg"): round(
                    float(v) * 1e3 if k.endswith("_m") else float(np.degrees(v)), 2
                )
                for k, v in self.layout.items()
            },
            "retries": list(self.retries),
        }


def infeasible_message(name: str, search: SearchResult, task: Task, limit_s: float) -> str:
    """One line naming the waypoints and constraints that kept every sample from verifying."""
    if not search.evaluations:
        return f"{name}: no sample could be evaluated within {limit_s:g} s"
    counts = Counter(f.constraint for e in search.evaluations for f in e.failures)
    best = search.best
    where = "; ".join(str(f) for f in best.failures[:3]) if best else ""
    cons = ", ".join(f"{c} x{n}" for c, n in counts.most_common()) or "none in layer 2"
    tail = f", failed at {where}" if where else ""
    return (
        f"{name}: no verified placement in {search.samples_tried} samples ({limit_s:g} s); "
        f"failing constraints: {cons}; best sample solved {best.solved}/{task.n_waypoints} "
        f"waypoints{tail}"
    )


def unreachable_grasp_message(
    name: str, task: Task, locs, bad: np.ndarray, field: DistanceField, shown: int = 4
) -> str:
    """One line naming grasp locations that no approach orientation reaches without collision."""
    cc = task.cone_clearance
    cone = np.rad2deg(task.cone_rad)
    parts = []
    for i in bad[:shown]:
        loc = locs[i]
        p = loc.position
        gap = float(np.asarray(field.distance(p[None]))[0])
        stage = (
            f"stage {loc.stages[0]}"
            if loc.stages[0] == loc.stages[1]
            else f"stages {loc.stages[0]}-{loc.stages[1]}"
        )
        gp = f", grasp point {loc.grasp_point}" if loc.grasp_point >= 0 else ""
        parts.append(
            f"location {i + 1} ({stage}{gp}, at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m, "
            f"{gap * 1e3:.0f} mm from the mold): the {cc.part[i]} comes "
            f"{(IK_CLEARANCE_M - cc.best_m[i]) * 1e3:.1f} mm too close even at its best tilt "
            f"({np.rad2deg(cc.tilt_rad[i]):+.0f} deg)"
        )
    more = f"; and {len(bad) - shown} more" if len(bad) > shown else ""
    return (
        f"{name}: collision constraint fails at {len(bad)} of {task.n_waypoints} grasp "
        f"locations wherever the robot stands (gripper and wrist within "
        f"{IK_CLEARANCE_M * 1e3:g} mm of the mold at every orientation of the +-{cone:g} deg "
        f"approach cone): " + "; ".join(parts) + more
    )


def arm_rejection_message(
    name: str, rejected: list[tuple[int, float]], placed, clearance_m: float
) -> str:
    """One line for verified samples turned down for coming too close to an arm placed earlier."""
    stages = Counter(st for st, _ in rejected)
    st, n = stages.most_common(1)[0]
    best = max(c for s, c in rejected if s == st)
    others = ", ".join(p.name for p in placed)
    return (
        f"{name}: {len(rejected)} samples solved every waypoint but failed the arm-arm "
        f"clearance to the {others} arm (needs {clearance_m * 1e3:.0f} mm); first failing "
        f"stage most often {st} ({n} samples), where the best of them kept "
        + (f"{best * 1e3:.0f} mm" if best >= 0 else f"no clearance ({-best * 1e3:.0f} mm overlap)")
    )


def check_capacity(task: Task, cmap: CapabilityMap) -> None:
    """Raise when the process needs more speed or force than the arm has anywhere (Sec. 7.7.1)."""
    reach = cmap.reachable
    if not reach.any():
        raise LayupError("the capability map has no reachable voxel")
    f_max = float(cmap.force_n[reach].max())
    v_max = float(cmap.speed_mps[reach].max())
    if task.force_n > f_max:
        raise InfeasibleError(
            f"{task.name}: force constraint fails at every waypoint (all {task.n_waypoints}): "
            f"the process needs {task.force_n:g} N, the arm applies at most {f_max:.0f} N in "
            "every direction anywhere in its workspace"
        )
    if task.speed_mps is not None and task.speed_mps > v_max:
        raise InfeasibleError(
            f"{task.name}: velocity constraint fails at every waypoint (all "
            f"{task.n_waypoints}): the process needs {task.speed_mps * 1e3:g} mm/s, the arm "
            f"reaches at most {v_max * 1e3:.0f} mm/s in every direction anywhere"
        )


class Usable(NamedTuple):
    """Whether an arm can work beside the others (:meth:`ArmCollision.usable`).

    Attributes:
        ok: every stage passes.
        clear: per configuration, whether it keeps the clearance in every stage it is used.
        worst: the clearance that decided, m.
        failure: the first stage that failed and its deciding clearance (m), or None.
    """

    ok: bool
    clear: np.ndarray
    worst: float
    failure: tuple[int, float] | None


class ArmCollision:
    """Sphere-sphere clearance between arms placed in the cell, stage by stage."""

    def __init__(self, clearance_m: float = PLACED_ARM_CLEARANCE_M) -> None:
        self.clearance_m = clearance_m
        self._models: dict[str, object] = {}

    def mold_spheres(
        self, tool: Tool, T_mold_robot: np.ndarray, Q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sphere centres (n, m, 3) in the mold frame and radii (m,) of an arm at every row of Q."""
        key = type(tool).__name__
        model = self._models.get(key)
        if model is None:
            model = placement_spheres(Iiwa14(payload=tool.payload), tool)
            self._models[key] = model
        c = model.centers_batch(Q)
        c = c @ T_mold_robot[:3, :3].T + T_mold_robot[:3, 3]
        return c, model.spheres.radii

    def clearances(
        self,
        a: tuple[np.ndarray, np.ndarray, np.ndarray],
        b: tuple[np.ndarray, np.ndarray, np.ndarray],
        stage: int,
    ) -> np.ndarray:
        """Per configuration of ``a`` used in ``stage``: its smallest clearance (m) to ``b``.

        Each argument is ``(centres (n, m, 3), radii (m,), stages (n, 2))``; the result has
        one entry per row of ``a`` (inf where the row is not used in the stage or nothing of
        ``b`` is near).
        """
        ca, ra, sa = a
        cb, rb, sb = b
        out = np.full(len(ca), math.inf)
        ia = np.flatnonzero((sa[:, 0] <= stage) & (sa[:, 1] >= stage))
        ib = np.flatnonzero((sb[:, 0] <= stage) & (sb[:, 1] >= stage))
        if not len(ia) or not len(ib):
            return out
        reach = float(ra.max() + rb.max()) + self.clearance_m + NEAR_SLACK_M
        pb = cb[ib].reshape(-1, 3)
        rad_b = np.tile(rb, len(ib))
        tree = cKDTree(pb)
        for i in ia:
            best = math.inf
            for j, nb in enumerate(tree.query_ball_point(ca[i], reach)):
                if nb:
                    d = np.linalg.norm(pb[nb] - ca[i, j], axis=1) - rad_b[nb] - ra[j]
                    best = min(best, float(d.min()))
            out[i] = best
        return out

    def usable(
        self,
        a: tuple[np.ndarray, np.ndarray, np.ndarray],
        others: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
        exhaustive: bool,
    ) -> Usable:
        """Whether arm ``a`` can work beside ``others`` at every stage.

        ``exhaustive``: every configuration of ``a`` must keep the clearance (a grasp plan
        fixes them). Otherwise ``a``'s configurations are alternatives (grasp locations the
        planner may choose): each stage needs at least one clear of every other arm.
        """
        ca, _, sa = a
        lo, hi = int(sa.min()), int(sa.max())
        stages = range(lo, hi + 1)
        clear = np.ones(len(ca), dtype=bool)
        worst = math.inf
        ok = True
        failure = None
        for st in stages:
            used = (sa[:, 0] <= st) & (sa[:, 1] >= st)
            if not used.any():
                continue
            c = np.full(len(ca), math.inf)
            for o in others:
                c = np.minimum(c, self.clearances(a, o, int(st)))
            good = c >= self.clearance_m
            clear &= good | ~used
            if exhaustive:
                decided = float(c[used].min())
                passed = bool(good[used].all())
            else:
                decided = float(c[used].max())
                passed = bool(good[used].any())
            worst = min(worst, decided)
            if not passed and failure is None:
                failure = (int(st), decided)
            ok &= passed
        return Usable(ok, clear, worst, failure)


def tool_arm_clearance(
    task: Task,
    tool: Tool,
    arms: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    n_tilts: int = 101,
) -> tuple[np.ndarray, float]:
    """Per grasp location, the best clearance (m) of the tool to the arms placed earlier.

    The gripper's spheres move rigidly with the flange, whose pose a location fixes up to the
    approach cone's tilt; wherever the grasping robot stands they sit at the same place. So
    the largest, over the cone, of their smallest clearance to the other arms' spheres in the
    location's stages bounds what any placement can keep. The nearest obstacle sphere is
    looked for among the 16 nearest centres, which can only overstate the clearance.

    Returns:
        ``(best (N,), slack)``: the clearances and how much more one between two checked
        tilts can be (m).
    """
    ts = tool.spheres()
    T_wp = task.T_mold_waypoints[0]
    T_tcp = task.T_flange_tcp[0]
    tilts = np.linspace(-task.cone_rad, task.cone_rad, max(2, n_tilts))
    best = np.full(len(T_wp), math.inf)
    trees: dict[int, tuple[cKDTree, np.ndarray]] = {}
    for i, (T, st) in enumerate(zip(T_wp, task.waypoint_stages, strict=True)):
        T_f = flange_poses(T[None], T_tcp[i][None], tilts).reshape(-1, 4, 4)
        c = np.matmul(T_f[:, :3, :3], ts.centers_flange.T).swapaxes(1, 2) + T_f[:, None, :3, 3]
        clr = np.full(len(tilts), math.inf)
        for stage in range(int(st[0]), int(st[1]) + 1):
            if stage not in trees:
                used = [(o[2][:, 0] <= stage) & (o[2][:, 1] >= stage) for o in arms]
                pts = np.concatenate(
                    [o[0][u].reshape(-1, 3) for o, u in zip(arms, used, strict=True)]
                )
                rad = np.concatenate(
                    [np.tile(o[1], int(u.sum())) for o, u in zip(arms, used, strict=True)]
                )
                trees[stage] = (cKDTree(pts), rad) if len(pts) else (None, rad)
            tree, rad = trees[stage]
            if tree is None:
                continue
            d, j = tree.query(c.reshape(-1, 3), k=min(16, len(rad)))
            d, j = d.reshape(c.shape[0] * c.shape[1], -1), j.reshape(c.shape[0] * c.shape[1], -1)
            gap = (d - rad[j]).min(axis=1).reshape(c.shape[:2]) - ts.radii
            clr = np.minimum(clr, gap.min(axis=1))
        best[i] = clr.max()
    lever = float(np.linalg.norm(ts.centers_flange - T_tcp[0][:3, 3], axis=1).max())
    return best, 0.5 * lever * float(tilts[1] - tilts[0])


#: Starts tried per grasp location when its configuration comes too close to another arm.
REPAIR_STARTS = 24
#: Locations re-solved per stage that has none clear of the other arms (nearest to clear first).
REPAIR_CANDIDATES = 4
#: A re-solved configuration this much clearer than needed ends the search for one.
REPAIR_MARGIN_M = 0.01


def clear_arms(
    ev: Evaluation,
    evaluator: ExactEvaluator,
    tool: Tool,
    others: Sequence[ArmKeepout],
    collide: ArmCollision,
    exhaustive: bool,
    rng: np.random.Generator,
    n_starts: int = REPAIR_STARTS,
) -> Evaluation | None:
    """Re-solve a grasping robot's locations with the elbow clear of the arms placed before.

    The IK settles on one of the many arm configurations that reach a location, the one its
    start leads to; on the built-in molds that one often put the grasping arm's elbow within
    the clearance of the draping arm's while another start reached the same location well
    clear. Each location that needs it is solved from ``n_starts`` other starts and takes the
    clearest solution that meets every IK constraint and keeps every stage that passed
    passing: with ``exhaustive`` (a grasp plan) every location too close in a stage it is used
    in; otherwise, in each stage without a clear location, up to ``REPAIR_CANDIDATES`` of its
    locations, nearest to clear first, until one is.

    Returns:
        The evaluation with those configurations if every stage then passes
        (:meth:`ArmCollision.usable`), else None.
    """
    task = evaluator.task
    Q = np.array(ev.q[0])
    st = task.waypoint_stages
    T = ev.placement.T_mold_robot
    need = collide.clearance_m
    stages = list(range(int(st[:, 0].min()), int(st[:, 1].max()) + 1))

    def gaps(q_rows: np.ndarray, rows: np.ndarray) -> dict[int, np.ndarray]:
        """Per stage, each row's clearance to the other arms (inf where it is not used)."""
        c, r = collide.mold_spheres(tool, T, q_rows)
        out = {}
        for s in stages:
            g = np.full(len(rows), math.inf)
            used = (st[rows, 0] <= s) & (st[rows, 1] >= s)
            if used.any():
                pts = c[used].reshape(-1, 3)
                rad = np.tile(r, int(used.sum()))
                for o in others:
                    gap = o.clearance(pts, rad, s, exact=True).reshape(int(used.sum()), -1)
                    g[used] = np.minimum(g[used], gap.min(axis=1))
            out[s] = g
        return out

    clr = gaps(Q, np.arange(len(Q)))
    changes: dict[tuple[int, int], np.ndarray] = {}

    def passing(s: int) -> bool:
        used = (st[:, 0] <= s) & (st[:, 1] >= s)
        good = clr[s][used] >= need
        return bool(good.all() if exhaustive else good.any())

    def improve(i: int, s: int) -> bool:
        # Stages that pass now and would not without location i's clearance: keep them.
        keep = []
        for s2 in range(int(st[i, 0]), int(st[i, 1]) + 1):
            if s2 != s and passing(s2) and clr[s2][i] >= need:
                saved = clr[s2][i]
                clr[s2][i] = -math.inf
                if not passing(s2):
                    keep.append(s2)
                clr[s2][i] = saved
        best_q, best = None, clr[s][i]
        for res in evaluator.other_solutions(ev, 0, i, n_starts, rng):
            if not res.success:
                continue
            g = gaps(res.q[None], np.array([i]))
            if any(g[s2][0] < need for s2 in keep) or g[s][0] <= best:
                continue
            best_q, best, best_g = res.q, g[s][0], g
            if best >= need + REPAIR_MARGIN_M:
                break
        if best_q is None:
            return False
        Q[i] = best_q
        for s2 in stages:
            clr[s2][i] = best_g[s2][0]
        changes[(0, i)] = best_q
        return best >= need

    for s in stages:
        if passing(s):
            continue
        used = np.flatnonzero((st[:, 0] <= s) & (st[:, 1] >= s))
        if exhaustive:
            for i in used[clr[s][used] < need]:
                if not improve(int(i), s):
                    return None
        else:
            order = used[np.argsort(-clr[s][used], kind="stable")][:REPAIR_CANDIDATES]
            if not any(improve(int(i), s) for i in order):
                return None
    if not changes:
        return None
    fixed = evaluator.with_configurations(ev, changes)
    Qf, stf = _configs(fixed, task)
    c, r = collide.mold_spheres(tool, T, Qf)
    ok = collide.usable((c, r, stf), [_as_arm(o) for o in others], exhaustive)[0]
    return fixed if ok else None


def keep_clear(
    ev: Evaluation,
    evaluator: ExactEvaluator,
    tool: Tool,
    arms: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    keepouts: Sequence[ArmKeepout],
    collide: ArmCollision,
    exhaustive: bool,
    rng: np.random.Generator,
) -> tuple[Evaluation | None, tuple[int, float] | None]:
    """``ev`` if its arm keeps clear of ``arms`` at every stage, else a repaired copy or None.

    A grasping robot's locations may be re-solved with the elbow elsewhere
    (:func:`clear_arms`, against ``keepouts``: the same arms); a stroke cannot.

    Returns:
        ``(evaluation or None, the first failing stage and its clearance of ev, or None)``.
    """
    task = evaluator.task
    Q, st = _configs(ev, task)
    c, r = collide.mold_spheres(tool, ev.placement.T_mold_robot, Q)
    check = collide.usable((c, r, st), arms, exhaustive)
    if check.ok:
        return ev, None
    if not task.continuous:
        # The arm may reach the same grasp with its elbow elsewhere, clear of the rest.
        fixed = clear_arms(ev, evaluator, tool, keepouts, collide, exhaustive, rng)
        if fixed is not None:
            return fixed, None
    return None, check.failure


def standing_arm(
    ev: Evaluation,
    task: Task,
    tool: Tool,
    arms: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    collide: ArmCollision,
    exhaustive: bool,
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], float]:
    """A placed arm as the robots placed after it see it, and its clearance to ``arms``.

    ``((centres (n, m, 3), radii (m,), stages (n, 2)), clearance (m))``: the spheres of the
    configurations it may use beside ``arms`` (all of them when ``arms`` is empty; the
    clearance is then inf).
    """
    Q, st = _configs(ev, task)
    c, r = collide.mold_spheres(tool, ev.placement.T_mold_robot, Q)
    worst = math.inf
    if arms:
        _, free, worst, _ = collide.usable((c, r, st), arms, exhaustive)
        # Later arms must keep clear of the configurations this one may actually use.
        c, st = c[free], st[free]
    return (c, r, st), worst


def _as_arm(o: ArmKeepout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return o.centres, o.radii, o.stages


def _configs(ev: Evaluation, task: Task) -> tuple[np.ndarray, np.ndarray]:
    Q = np.concatenate(ev.q)
    ok = ~np.isnan(Q).any(axis=1)
    return Q[ok], task.waypoint_stages[ok]


def grasping_tasks(
    result: DrapeResult,
    field: DistanceField,
    gripper,
    grasp_plan,
    keepout: ArmKeepout | None = None,
):
    """Both grasping robots' tasks: ``(tasks, dropped locations per robot)``.

    ``keepout``: the arms placed before, which the grasp tasks' orientations keep clear of
    (:func:`plans.placement.tasks.grasp_task`).

    Raises:
        InfeasibleError: a planned location (or, without a plan, every location of the band)
            cannot be approached without touching the mold.
    """
    tasks: dict[str, Task] = {}
    dropped: dict[str, int] = {}
    unreachable: list[str] = []
    for r, name in ((0, "grasp1"), (1, "grasp2")):
        locs = grasp_locations(result, r, grasp_plan)
        task = grasp_task(locs, name, field, gripper, keepout=keepout)
        bad = task.cone_clearance.impossible(IK_CLEARANCE_M)
        if len(bad) and grasp_plan is not None:
            # A planned location the gripper cannot reach without touching the mold fails
            # wherever the robot stands: say which, now, rather than after a search.
            unreachable.append(unreachable_grasp_message(name, task, locs, bad, field))
            continue
        if len(bad):
            # Without a plan the locations are the band the grasp planner may choose from;
            # those the open jaw cannot approach are no choice for it either.
            keep = np.setdiff1d(np.arange(len(locs)), bad)
            if not len(keep):
                raise InfeasibleError(unreachable_grasp_message(name, task, locs, bad, field))
            locs = [locs[i] for i in keep]
            task = grasp_task(locs, name, field, gripper, keepout=keepout)
        dropped[name] = int(len(bad))
        tasks[name] = task
    if unreachable:
        raise InfeasibleError(" | ".join(unreachable))
    return tasks, dropped


def place_cell(
    mold: Mold,
    result: DrapeResult,
    cmap: CapabilityMap,
    time_limit_s: float = 30.0,
    seed: int = 0,
    speed_mps: float = 0.03,
    force_n: float = 20.0,
    grasp_plan=None,
    workers: int | None = None,
    keepout_m: float = 0.45,
    arm_clearance_m: float = PLACED_ARM_CLEARANCE_M,
    grasp_planner: Callable[[ArmKeepout, dict[int, float]], tuple] | None = None,
) -> CellPlacement:
    """Place the draping robot and both grasping robots around a draped mold.

    Args:
        mold: the mold (``footprint``, ``distance_field()``).
        result: its drape result (paths, expert grasp points, draped net).
        cmap: the capability map of the iiwa flange.
        time_limit_s: time limit of each robot's anytime search (s).
        seed: seed of every random choice.
        speed_mps: roller speed (m/s).
        force_n: drape force (N).
        grasp_plan: optional grasp plan (``grasp.json`` path or dict) for the grasp locations.
        workers: processes per search (default: one per core, at most two).
        keepout_m: smallest distance between two base centres (m).
        arm_clearance_m: smallest clearance between spheres of two arms at any stage (m).
        grasp_planner: plans the grasps once the draping robot stands, around its arm:
            called with the arm as an :class:`ArmKeepout` (stage by stage, this clearance plus
            a margin) and the grasping robots' bearings ``{0: grasp1, 1: grasp2}`` (rad), it
            returns ``(problem, plan)`` (:func:`plans.grasp.plan.grasp_planner`); the grasping
            robots are then placed for that plan's locations. Not with ``grasp_plan``.

    Returns:
        The cell placement; every robot verified.

    Raises:
        InfeasibleError: a robot has no verified placement; the message names the failing
            waypoints and constraints.
    """
    if grasp_plan is not None and grasp_planner is not None:
        raise LayupError("give a grasp plan or a grasp planner, not both")
    t0 = time.perf_counter()
    cp = _CellPlanner(mold, result, cmap, time_limit_s, seed, speed_mps, force_n, workers,
                      keepout_m, arm_clearance_m)  # fmt: skip
    tasks = {"drape": cp.drape}
    dropped: dict[str, int] = {}
    if grasp_planner is None:
        grasp_tasks, dropped = grasping_tasks(result, cp.field, cp.gripper, grasp_plan)
        tasks |= grasp_tasks
    for t in tasks.values():
        check_capacity(t, cmap)
    sides = choose_sides(tasks["drape"], cmap, cp.field, cp.box, seed)
    cp.prep_s += time.perf_counter() - t0
    # With a grasp planner, the grasping robots may be placed again after a failure: in the
    # other layout of a front/back split, then with the grasps planned around a wider
    # keep-out (GRASP_PLANNING_MARGINS_M); and if none of those works, all of it again with
    # the draping robot on the mold's other side (the mirrored layout), where its arm may
    # leave the grasps room. The grasps are planned once per draping robot, margin and
    # layout (each robot holds the ply on its side).
    attempts = [_Attempt(sides, None)]
    if grasp_planner is not None:
        other = SIDES if sides["drape"] == SIDES_MIRRORED["drape"] else SIDES_MIRRORED
        attempts = [
            _Attempt(lay, m)
            for drape_sides in (sides, other)
            for m in GRASP_PLANNING_MARGINS_M
            for lay in layouts_after(drape_sides, result)
        ]
    drapes: dict[float, _Placed | InfeasibleError] = {}
    failures: list[str] = []
    first = ""
    for n, attempt in enumerate(attempts):
        placed, planned, plan_json, name = None, None, grasp_plan, "drape"
        try:
            bearing = attempt.sides["drape"]
            if bearing not in drapes:
                try:
                    drapes[bearing] = cp.place("drape", 0, tasks["drape"], attempt.sides,
                                               _Placed(), grasp_plan)  # fmt: skip
                except InfeasibleError as exc:
                    drapes[bearing] = exc
            if isinstance(drapes[bearing], InfeasibleError):
                raise drapes[bearing]
            placed, name = drapes[bearing], "grasp1"
            if grasp_planner is not None:
                planned, plan_json, attempt_tasks, dropped = cp.plan_grasps(
                    grasp_planner, placed, attempt
                )
            else:
                attempt_tasks = tasks
            for k, name in ((1, "grasp1"), (2, "grasp2")):
                placed = cp.place(name, k, attempt_tasks[name], attempt.sides, placed, plan_json)
        except InfeasibleError as exc:
            if n == 0 and name == "drape":
                raise  # where choose_sides put it: the draping robot's own failure, in full
            failed = f"{attempt.label}: {name} has no verified placement"
            if n + 1 >= len(attempts):
                if failures:
                    # The first attempt's reason (default layout and margin) in full.
                    tried = "; ".join([*failures[1:], failed])
                    raise InfeasibleError(f"{first} (placed again, failed too: {tried})") from None
                raise
            if not failures:
                first = f"{exc} [{attempts[0].label}]"
            failures.append(failed)
            log.info("%s; trying %s", failed, attempts[n + 1].label)
            continue
        xy = [p.evaluation.placement.xy for p in placed.robots]
        base = min(float(np.linalg.norm(xy[i] - xy[j])) for i in range(3) for j in range(i + 1, 3))
        layout = dict(attempt.sides)
        if attempt.margin is not None:
            layout["keepout_margin_m"] = attempt.margin
        return CellPlacement(tuple(placed.robots), placed.clear, base, cp.prep_s, dropped,
                             planned, layout, tuple(failures))  # fmt: skip
    raise AssertionError("unreachable: the last attempt returns or raises")


@dataclass(frozen=True)
class _Attempt:
    """One way to place the grasping robots: their sides, and the grasp plan's margin.

    ``margin`` is what the grasp planner keeps from the draping arm on top of the arm
    clearance (m); None when the grasps are given, not planned.
    """

    sides: dict[str, float]
    margin: float | None

    @property
    def label(self) -> str:
        return _attempt_label((self.sides, self.margin))


@dataclass(frozen=True)
class _Placed:
    """The robots placed so far, as the next one sees them: placements, arms, keep-outs."""

    robots: tuple[RobotPlacement, ...] = ()
    arms: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...] = ()
    keepouts: tuple[ArmKeepout, ...] = ()
    #: Smallest clearance between the placed arms at any stage (m).
    clear: float = math.inf


class _KeepClear:
    """The anytime search's acceptance test: the arm keeps clear of the arms placed before.

    A candidate whose grasping arm comes too close may be repaired (:func:`keep_clear`);
    the stages that failed are kept in ``rejected`` for the refusal's message.
    """

    def __init__(self, cp: _CellPlanner, evaluator: ExactEvaluator, tool, placed: _Placed,
                 exhaustive: bool, k: int) -> None:  # fmt: skip
        self.cp, self.evaluator, self.tool = cp, evaluator, tool
        self.placed, self.exhaustive, self.k = placed, exhaustive, k
        self.rejected: list[tuple[int, float]] = []

    def __call__(self, ev: Evaluation) -> bool | Evaluation:
        if not self.placed.arms:
            return True
        rng = np.random.default_rng([self.cp.seed, self.k, len(self.rejected)])
        got, failure = keep_clear(ev, self.evaluator, self.tool, list(self.placed.arms),
                                  self.placed.keepouts, self.cp.collide, self.exhaustive,
                                  rng)  # fmt: skip
        if got is ev:
            return True
        if got is not None:
            return got
        if failure is not None:
            self.rejected.append(failure)
        return False


@dataclass
class _CellPlanner:
    """What placing each robot of one cell shares: the mold, the map, the settings."""

    mold: object
    result: object
    cmap: CapabilityMap
    time_limit_s: float
    seed: int
    speed_mps: float
    force_n: float
    workers: int | None
    keepout_m: float
    arm_clearance_m: float
    prep_s: float = 0.0
    plans: dict[tuple, tuple | InfeasibleError] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.field = self.mold.distance_field()
        fp = self.mold.footprint
        self.box = (fp.u_min, fp.u_max, fp.v_min, fp.v_max)
        self.roller, self.gripper = placement_roller(), Gripper()
        self.drape = drape_task(self.result.paths, self.field, self.roller, self.speed_mps,
                                self.force_n)  # fmt: skip
        self.collide = ArmCollision(self.arm_clearance_m)

    def plan_grasps(self, grasp_planner, drape: _Placed, attempt: _Attempt):
        """Plan the grasps around the standing draping arm.

        Returns ``((problem, plan), grasp.json dict, the grasping tasks, dropped locations)``.

        The planner asks ``attempt.margin`` on top of the arm clearance, as it does of the
        mold (PLANNING_MARGIN_M), and each grasping robot holds the ply on its own side. A
        plan that failed is not asked again for another layout with the same bearings.
        """
        bearings = {0: attempt.sides["grasp1"], 1: attempt.sides["grasp2"]}
        key = (attempt.sides["drape"], attempt.margin, bearings[0], bearings[1])
        if key not in self.plans:
            keepout = ArmKeepout(*drape.arms[0], self.arm_clearance_m + attempt.margin)
            try:
                self.plans[key] = grasp_planner(keepout, bearings)
            except InfeasibleError as exc:
                self.plans[key] = exc
        planned = self.plans[key]
        if isinstance(planned, InfeasibleError):
            raise planned
        t0 = time.perf_counter()
        plan_json = planned[1].to_json(planned[0])
        tasks, dropped = grasping_tasks(self.result, self.field, self.gripper, plan_json,
                                        drape.keepouts[0])  # fmt: skip
        for t in tasks.values():
            check_capacity(t, self.cmap)
        self.prep_s += time.perf_counter() - t0
        return planned, plan_json, tasks, dropped

    def place(self, name: str, k: int, task: Task, sides: dict[str, float], placed: _Placed,
              grasp_plan) -> _Placed:  # fmt: skip
        """Place robot ``name`` (the ``k``-th) beside ``placed``; the cell with it.

        Raises:
            InfeasibleError: no verified placement keeps clear of the arms placed before.
        """
        tool = self.roller if name == "drape" else self.gripper
        feasible = FeasibleSet(
            self.box,
            sector=(sides[name], SECTOR_HALF_WIDTH),
            keepout=tuple(
                (p.evaluation.placement.x_m, p.evaluation.placement.y_m) for p in placed.robots
            ),  # fmt: skip
            keepout_m=self.keepout_m,
        )
        evaluator = ExactEvaluator(task, tool, self.field, seed=self.seed + k, cmap=self.cmap)
        if placed.arms and grasp_plan is not None:
            self._check_locations(name, task, tool, placed)
        exhaustive = grasp_plan is not None
        accept = _KeepClear(self, evaluator, tool, placed, exhaustive, k)
        search = anytime_search(
            evaluator,
            layer1_sampler(Layer1(task, self.cmap, field=self.field), feasible),
            self.time_limit_s,
            seed=self.seed + 101 * k,
            workers=self.workers,
            accept=accept,
        )
        if not search.accepted:
            msg = infeasible_message(name, search, task, self.time_limit_s)
            if accept.rejected:
                msg = arm_rejection_message(name, accept.rejected, list(placed.robots),
                                            self.arm_clearance_m) + "; " + msg  # fmt: skip
            raise InfeasibleError(msg)
        ev = search.best
        arm, worst = standing_arm(ev, task, tool, list(placed.arms), self.collide, exhaustive)
        kind = "roller" if name == "drape" else "gripper"
        return _Placed(
            (*placed.robots, RobotPlacement(name, task, ev, search, kind)),
            (*placed.arms, arm),
            (*placed.keepouts, ArmKeepout(*arm, self.arm_clearance_m)),
            min(placed.clear, worst),
        )

    def _check_locations(self, name: str, task: Task, tool, placed: _Placed) -> None:
        """Refuse planned grasp locations too close to a placed arm at every tilt of the cone.

        Such a location fails wherever this robot stands: say so before any search.
        """
        best, slack = tool_arm_clearance(task, tool, list(placed.arms))
        bad = np.flatnonzero(best + slack < self.arm_clearance_m)
        if not len(bad):
            return
        others = ", ".join(p.name for p in placed.robots)
        where = "; ".join(
            f"location {i + 1} (stage {task.waypoint_stages[i][0]}): "
            + (f"{best[i] * 1e3:.0f} mm" if best[i] >= 0.0 else "overlapping")
            for i in bad[:4]
        )
        raise InfeasibleError(
            f"{name}: at {len(bad)} of {task.n_waypoints} planned grasp locations the gripper "
            f"comes closer to the {others} arm than {self.arm_clearance_m * 1e3:.0f} mm in that "
            f"stage at every tilt of its approach cone, wherever the robot stands ({where}); "
            "the grasp plan must hold the ply elsewhere there"
        )
