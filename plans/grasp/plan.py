"""The grasp plan of a job: both robots' sequences, combined on the shared ply, as a file.

``plan_grasps`` runs the search for each robot on its virtual partition, then refines the two
nominal sequences together so the shared unconformed ply stays off the mold (Fig. 17), and
classifies each stage change as hold, reposition or regrasp (Fig. 13).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import TYPE_CHECKING

import numpy as np

from plans.grasp.approach import ArmKeepout
from plans.grasp.problem import RELEASE, ROBOT_NAMES, GraspProblem, StageEval
from plans.grasp.search import Evaluator, NodeResult, RobotSearch, Worker, plan_robot

if TYPE_CHECKING:
    from plans.drape.result import DrapeResult


log = logging.getLogger(__name__)

HOLD_TOLERANCE_M = 1e-6
#: How far from the fingers' centre a closing gripper still takes a ply edge, m (half the
#: open jaw); and how far off the mold or table an edge must hang for the fingers to close
#: round it, m.
GRASP_REACH_M = 0.02
PICKUP_CLEARANCE_M = 0.02


@dataclass(frozen=True)
class StageGrasp:
    """What one robot does during one stage of the final plan.

    Attributes:
        stage: Stage (1-based).
        gp: Grasp point index, or :data:`plans.grasp.problem.RELEASE` (holding nothing).
        nodes: Its two ply nodes (None when released).
        location: Grasp location in the mold frame (3,), m (NaN when released).
        action: How the robot got here from the previous stage: ``grasp`` (first stage),
            ``hold``, ``reposition`` (same grasp point, new location), ``regrasp``,
            ``release`` (lets go of the ply before this stage) or ``released`` (let go
            before an earlier stage).
        energy_j: Energy of the robot's own plan at this stage, J.
        colliding_fraction: Its ``n_c / n_f``.
        max_strain: Its largest link strain.
        pickup: For a ``regrasp`` that cannot slide, where the new grasp point's centre
            hangs once the gripper has let go of its old one (mold frame, m; :func:`pickups`).
            None otherwise.
        slide: For a ``regrasp`` along the edge, the way the open fingers' centre slides
            from the old grasp point to the new one, (n, 3) mold frame, m (:func:`slides`);
            the gripper closes at its end and carries the new point to ``location``.
    """

    stage: int
    gp: int | None
    nodes: tuple[tuple[int, int], tuple[int, int]] | None
    location: np.ndarray
    action: str
    energy_j: float
    colliding_fraction: float
    max_strain: float = 0.0
    pickup: np.ndarray | None = None
    slide: np.ndarray | None = None


@dataclass(frozen=True)
class CombinedStage:
    """Both grippers together on the whole ply at one stage.

    Attributes:
        stage: Stage (1-based).
        energy_j: Energy of the shared ply, J.
        n_colliding: Unconformed particles (not due this stage) touching the mold.
        n_tested: Such particles tested.
        cost: Stage cost of the shared state.
        colliding: Mask of the colliding particles ``(rows, cols)``.
        positions: The ply state ``(rows, cols, 3)``, m.
        max_strain: Largest link strain of the shared state.
    """

    stage: int
    energy_j: float
    n_colliding: int
    n_tested: int
    cost: float
    colliding: np.ndarray = field(repr=False)
    positions: np.ndarray = field(repr=False)
    max_strain: float = 0.0


@dataclass
class GraspPlan:
    """The final grasp plan.

    Attributes:
        searches: The per-robot searches (nominal sequences).
        robots: The final sequence of each robot after the combined refinement.
        combined: The shared ply at every stage under the final sequences.
        time_s: Wall time of the whole plan, s.
        combined_time_s: Of which the combined refinement, s.
        problems: Stages where the ply cannot be kept off the mold, with the reason.
    """

    searches: list[RobotSearch]
    robots: list[list[StageGrasp]]
    combined: list[CombinedStage]
    time_s: float
    combined_time_s: float
    problems: list[str]

    def counts(self, robot: int) -> dict:
        """Regrasps and repositions of one robot, and the stage it lets go before (or None)."""
        acts = [g.action for g in self.robots[robot]]
        return {
            "regrasps": acts.count("regrasp"),
            "repositions": acts.count("reposition"),
            "holds": acts.count("hold"),
            "releases_at_stage": next(
                (g.stage for g in self.robots[robot] if g.action == "release"), None
            ),
        }

    def colliding_particles(self, partition: np.ndarray, robot: int | None = None) -> int:
        """Count unconformed particles touching the mold over all stages.

        Only those on one robot's side and the partition line when ``robot`` is given.
        """
        total = 0
        for c in self.combined:
            mask = c.colliding
            if robot is not None:
                mask = mask & ((partition == robot) | (partition == -1))
            total += int(mask.sum())
        return total

    def summary(self, partition: np.ndarray) -> dict:
        """The ``--json`` object of ``layup grasp``."""
        robots = []
        for s in self.searches:
            robots.append(
                {
                    "name": ROBOT_NAMES[s.robot],
                    "nodes_total": s.nodes_total,
                    "nodes_evaluated": s.nodes_evaluated,
                    "cost": s.path.cost,
                    "initial_cost": s.initial_cost,
                    **self.counts(s.robot),
                    "colliding_particles": self.colliding_particles(partition, s.robot),
                    "solves": s.solves,
                    "unconverged_solves": s.unconverged,
                    "time_s": round(s.time_s, 3),
                    "stop_reason": s.stop_reason,
                }
            )
        return {
            "robots": robots,
            "colliding_particles": self.colliding_particles(partition),
            "stages": len(self.combined),
            "problems": self.problems,
            "time_s": round(self.time_s, 3),
            "combined_time_s": round(self.combined_time_s, 3),
        }

    def to_json(self, problem: GraspProblem) -> dict:
        """The plan file: per robot per stage, grasp point, location, energy, contact, action."""
        out = self.summary(problem.partition)
        out["robots_plan"] = [
            {
                "name": ROBOT_NAMES[r],
                "stages": [
                    {
                        "stage": g.stage,
                        # null while the robot has let go of the ply (actions release, released)
                        "grasp_point": None if g.gp == RELEASE else g.gp,
                        "nodes": None if g.nodes is None else [list(g.nodes[0]), list(g.nodes[1])],
                        "location_m": None
                        if g.gp == RELEASE
                        else [round(float(v), 6) for v in g.location],
                        "energy_j": g.energy_j,
                        "colliding_fraction": g.colliding_fraction,
                        "max_link_strain": round(g.max_strain, 5),
                        "action": g.action,
                        **(
                            {"pickup_m": [round(float(v), 6) for v in g.pickup]}
                            if g.pickup is not None
                            else {}
                        ),
                        **(
                            {"slide_m": [[round(float(v), 6) for v in p] for p in g.slide]}
                            if g.slide is not None
                            else {}
                        ),
                    }
                    for g in self.robots[r]
                ],
            }
            for r in range(len(self.robots))
        ]
        out["combined"] = [
            {
                "stage": c.stage,
                "energy_j": c.energy_j,
                "colliding_particles": c.n_colliding,
                "tested_particles": c.n_tested,
                "cost": c.cost,
                "max_link_strain": round(c.max_strain, 5),
            }
            for c in self.combined
        ]
        s = problem.settings
        out["settings"] = {
            "weights": [s.w_energy, s.w_collision, s.w_regrasp],
            "collision_threshold_m": s.collision_threshold_m,
            "max_height_m": s.max_height_m,
            "step_m": s.step_m,
            "max_link_strain": s.max_link_strain,
            "allow_release": s.allow_release,
        }
        return out

    def save(self, path: str | FsPath, problem: GraspProblem) -> None:
        """Write ``grasp.json``."""
        FsPath(path).write_text(json.dumps(self.to_json(problem), indent=1))


def classify(seq: list[tuple[int, np.ndarray]]) -> list[str]:
    """Action into each stage from the previous one (Fig. 13), and letting go."""
    acts = []
    for k, (gp, loc) in enumerate(seq):
        if gp == RELEASE:
            acts.append("released" if k and seq[k - 1][0] == RELEASE else "release")
        elif k == 0:
            acts.append("grasp")
        elif gp != seq[k - 1][0]:
            acts.append("regrasp")
        elif np.linalg.norm(loc - seq[k - 1][1]) > HOLD_TOLERANCE_M:
            acts.append("reposition")
        else:
            acts.append("hold")
    return acts


def _regrasps(acts: list[list[str]]):
    """``(stage index, robot)`` of every regrasp, in stage order (index 0 is stage 1)."""
    for k in range(1, len(acts[0])):
        for r in (0, 1):
            if acts[r][k] == "regrasp":
                yield k, r


def _edge_run(problem: GraspProblem, gp_from: int, gp_to: int) -> list[tuple] | None:
    """The edge nodes from one grasp point's first node to the other's last, in order.

    None when the two are not on the same edge (a slide cannot turn a corner of the ply).
    """
    a, b = problem.grasp_points[gp_from], problem.grasp_points[gp_to]
    if a.edge != b.edge:
        return None
    axis = 0 if a.edge in ("x_min", "x_max") else 1  # the grid index that runs along the edge
    fixed_idx = a.nodes[0][1 - axis]
    lo_a, lo_b = min(n[axis] for n in a.nodes), min(n[axis] for n in b.nodes)
    step = 1 if lo_b >= lo_a else -1
    out = []
    for i in range(lo_a, lo_b + step, step):
        pair = []
        for j in (i, i + 1):
            rc = [0, 0]
            rc[axis], rc[1 - axis] = j, fixed_idx
            pair.append(tuple(rc))
        out.append(tuple(pair))
    return out


def slides(
    problem: GraspProblem, holds: list[list[tuple]], acts: list[list[str]]
) -> dict[tuple[int, int], np.ndarray]:
    """How each regrasp along an edge slides: ``{(robot, stage): centres (n, 3)}``.

    The paper's regrasp (Sec. 6.3): the gripper opens, slides along the edge to the next
    grasp point and closes, the edge lying in the open fingers' gap all the way, so the ply
    stays supported. At the start of stage ``k`` the stages before it are tacked and the
    other gripper holds where it held in stage ``k - 1`` (unless it lets go then). The open
    fingers move one link at a time: each step's edge pair is held where the previous
    equilibrium put it and the one before is let go, so the way follows the edge as it
    hangs while the support moves along it. A slide exists only along one edge (not round
    a corner) and over edge nodes the roller has not tacked; other regrasps are left to
    :func:`pickups`.

    Args:
        problem: The grasp problem.
        holds: Per stage (index 0 is stage 1), each robot's ``(grasp point, lattice yz)``.
        acts: Per robot, the action into each stage (:func:`classify`).
    """
    out: dict[tuple[int, int], np.ndarray] = {}
    for k, r in _regrasps(acts):
        st = k + 1
        run = _edge_run(problem, holds[k - 1][r][0], holds[k][r][0])
        if run is None or any(problem.stage[n] < st for pair in run for n in pair):
            continue
        fixed = problem.fixed_mask(None, st).copy()
        targets = problem.nodes.copy()
        other = 1 - r
        if acts[other][k] not in ("release", "released") and holds[k - 1][other][0] != RELEASE:
            gp, yz = holds[k - 1][other]
            (a, b), (pa, pb) = problem.grasp_points[gp].nodes, problem.grasp_targets(gp, yz)
            fixed[a] = fixed[b] = True
            targets[a], targets[b] = pa, pb
        (a, b), (pa, pb) = run[0], problem.grasp_targets(*holds[k - 1][r])
        state = None
        centres = [0.5 * (pa + pb)]
        for pair in run[1:]:
            if state is None:
                f, t = fixed.copy(), targets.copy()
                f[a] = f[b] = True
                t[a], t[b] = pa, pb
                state = problem.solver.solve(f, t)
            x = state.positions
            f, t = fixed.copy(), targets.copy()
            for n in pair:
                f[n] = True
                t[n] = x[n]
            centres.append(0.5 * (x[pair[0]] + x[pair[1]]))
            state = problem.solver.solve(f, t, warm=state)
        out[(r, st)] = np.array(centres)
    return out


def pickups(
    problem: GraspProblem, holds: list[list[tuple]], acts: list[list[str]]
) -> dict[tuple[int, int], np.ndarray]:
    """Where each regrasp finds its new grasp point: ``{(robot, stage): centre (3,)}``.

    At the start of stage ``k`` the ply's stages before ``k`` are tacked on the mold and the
    regrasping gripper has let go of its old point, so the ply hangs from the other gripper
    where it held in stage ``k - 1``, or from nothing when that one lets go at the same time
    (the schedule moves both grasping robots at once). The new point's two nodes in that
    equilibrium (the drape model the planner prices stages with) give the centre.

    Args:
        problem: The grasp problem.
        holds: Per stage (index 0 is stage 1), each robot's ``(grasp point, lattice yz)``.
        acts: Per robot, the action into each stage (:func:`classify`).
    """
    out: dict[tuple[int, int], np.ndarray] = {}
    for k, r in _regrasps(acts):
        other = 1 - r
        lets_go = acts[other][k] in ("regrasp", "release", "released")
        state = problem.solve(None, k + 1, [] if lets_go else [holds[k - 1][other]])
        a, b = problem.grasp_points[holds[k][r][0]].nodes
        out[(r, k + 1)] = 0.5 * (state.positions[a] + state.positions[b])
    return out


def _unsupported_regrasps(problem: GraspProblem, robots: list[list[StageGrasp]]) -> str | None:
    """One line on the regrasps whose new point is not where the fingers close, or None.

    The motion plan closes a regrasping gripper at the stage's location; once the old point
    is let go, the new one hangs where :func:`pickups` found it. Farther than
    :data:`GRASP_REACH_M` from the location the fingers close on nothing, and the run calls
    for a person to present the edge.
    """
    off = []
    for r, seq in enumerate(robots):
        for g in seq:
            if g.pickup is None:
                continue
            d = float(np.linalg.norm(g.pickup - g.location))
            if d > GRASP_REACH_M:
                clear = float(problem.field.distance(g.pickup[None])[0])
                off.append((g.stage, ROBOT_NAMES[r], d, clear < PICKUP_CLEARANCE_M))
    if not off:
        return None
    ds = [d for _, _, d, _ in off]
    down = sum(1 for *_, low in off if low)
    stages = sorted({st for st, *_ in off})
    return (
        f"stages {', '.join(map(str, stages))}: {len(off)} regrasps find no ply between the "
        f"fingers: once the old point is let go the new one falls {min(ds) * 1e3:.0f}-"
        f"{max(ds) * 1e3:.0f} mm from where the gripper closes ({down} of them onto the "
        "mold or table, where no gripper can take it); the run calls for a person to "
        "present the edge at each; slides along an edge, holds and repositions keep the ply "
        "supported"
    )


def plan_grasps(
    problem: GraspProblem,
    time_limit_s: float = 60.0,
    workers: int | None = None,
    searches: list[RobotSearch] | None = None,
) -> GraspPlan:
    """Plan both robots and combine them.

    Args:
        problem: The grasp problem.
        time_limit_s: Time limit of each robot's anytime search, s.
        workers: Worker processes (default: one per core, at most two).
        searches: Per-robot searches already made (skip the search).
    """
    t0 = time.perf_counter()
    with Evaluator(problem, workers) as ev:
        if searches is None:
            searches = [plan_robot(problem, r, ev, time_limit_s) for r in (0, 1)]
        t1 = time.perf_counter()
        stages = list(range(1, problem.n_stages + 1))
        nominal = {s.robot: {n.stage: n for n in s.path.nodes} for s in searches}
        calls = [(st, Worker.combined, (st, _candidates(searches, nominal, st))) for st in stages]
        refined = ev.map(calls)
        states = ev.map(
            [
                (st, Worker.combined_state, (st, holds))
                for st, (holds, _, _) in zip(stages, refined, strict=True)
            ]
        )
        t2 = time.perf_counter()
    robots: list[list[StageGrasp]] = []
    all_holds = [holds for holds, _, _ in refined]
    all_acts = [classify([(h[r][0], problem.location(*h[r])) for h in all_holds]) for r in (0, 1)]
    slid = slides(problem, all_holds, all_acts)
    picks = {key: p for key, p in pickups(problem, all_holds, all_acts).items() if key not in slid}
    for r in (0, 1):
        seq = [(holds[r][0], problem.location(*holds[r])) for holds, _, _ in refined]
        acts = all_acts[r]
        own: dict[int, NodeResult] = nominal[r]
        robots.append(
            [
                StageGrasp(
                    stage=st,
                    gp=gp,
                    nodes=None if gp == RELEASE else problem.grasp_points[gp].nodes,
                    location=loc,
                    action=act,
                    energy_j=own[st].energy_j,
                    colliding_fraction=own[st].n_colliding / own[st].n_tested
                    if own[st].n_tested
                    else 0.0,
                    max_strain=own[st].max_strain,
                    pickup=picks.get((r, st)),
                    slide=slid.get((r, st)),
                )
                for st, (gp, loc), act in zip(stages, seq, acts, strict=True)
            ]
        )
    combined = []
    problems = []
    for st, (holds, ev_, _), pos in zip(stages, refined, states, strict=True):
        ev_: StageEval
        combined.append(
            CombinedStage(
                st, ev_.energy_j, ev_.n_colliding, ev_.n_tested, ev_.cost, ev_.colliding, pos,
                ev_.max_strain,
            )
        )  # fmt: skip
        limit = problem.settings.max_link_strain
        if ev_.max_strain > limit:
            problems.append(
                f"stage {st}: the grasps stretch the ply by {100 * ev_.max_strain:.1f} % "
                f"(limit {100 * limit:.0f} %): no grasp left keeps it within the limit, and "
                "letting go costs more; add stages or allow other edges"
            )
        if ev_.n_colliding:
            reason = _why(problem, st, holds, ev_.colliding)
            problems.append(
                f"stage {st}: {ev_.n_colliding} unconformed particles still touch the mold "
                f"with both grippers refined; {reason}"
            )
    for srch in searches:
        if srch.stop_reason == "time limit":
            problems.append(
                f"{ROBOT_NAMES[srch.robot]}'s grasp search stopped at its time limit "
                f"({srch.time_s:.0f} s) before converging: the plan depends on this machine's "
                "speed and load; give it more time (--grasp-time-limit) for a reproducible plan"
            )
    lost = _unsupported_regrasps(problem, robots)
    if lost:
        problems.append(lost)
    for p in problems:
        log.warning("%s", p)
    return GraspPlan(searches, robots, combined, time.perf_counter() - t0, t2 - t1, problems)


def grasp_planner(
    result: DrapeResult,
    mold_field,
    material=None,
    time_limit_s: float = 60.0,
    workers: int | None = None,
    settings=None,
) -> Callable[[ArmKeepout], tuple[GraspProblem, GraspPlan]]:
    """A planner for ``plans.placement.cell.place_cell(grasp_planner=...)``.

    Called with the arms placed before the grasping robots (the draping arm, stage by stage),
    and optionally the bearings the grasping robots will stand at (by robot index, rad: each
    then holds the ply on its own side, :class:`GraspProblem`'s ``sides``), it plans both
    robots' grasps where the open jaw clears the mold and those arms, and returns
    ``(problem, plan)``.

    Args:
        result: The drape result.
        mold_field: The mold's distance field.
        material: The ply's material.
        time_limit_s: Time limit of each robot's anytime search, s.
        workers: Worker processes (default: one per core, at most two).
        settings: Grasp search settings (:class:`plans.grasp.problem.GraspSettings`).
    """

    def plan(
        keepout: ArmKeepout, sides: dict[int, float] | None = None
    ) -> tuple[GraspProblem, GraspPlan]:
        problem = GraspProblem(result, mold_field, material, settings, keepout=keepout,
                               sides=sides)  # fmt: skip
        return problem, plan_grasps(problem, time_limit_s, workers)

    return plan


def _candidates(searches, nominal, stage: int, k: int = 2) -> list[list[tuple]]:
    """Return the grasp pairs to try on the shared ply.

    The nominal pair first, then the pairs of each robot's ``k`` best evaluated nodes. A robot
    whose nominal sequence lets go (:data:`RELEASE`) by this stage stays let go, and one that
    holds on keeps holding: a sequence never picks the ply up again once released.
    """
    best = []
    for s in searches:
        nodes = sorted(s.evaluated.get(stage, {}).values(), key=lambda n: n.cost)[:k]
        nom = nominal[s.robot][stage]
        alt = [n for n in nodes if n.gp != nom.gp and n.gp != RELEASE]
        best.append([nom] + ([] if nom.gp == RELEASE else alt))
    pairs = [[(a.gp, a.yz), (b.gp, b.yz)] for a in best[0][:k] for b in best[1][:k]]
    return pairs


def _why(problem: GraspProblem, stage: int, holds, colliding: np.ndarray) -> str:
    s = problem.settings
    released = [ROBOT_NAMES[r] for r, (gp, _) in enumerate(holds) if gp == RELEASE]
    if released:
        who = " and ".join(released)
        return (
            f"{who} let go of the ply by this stage: every grasp point left would have to "
            f"stretch its flap beyond {100 * s.max_link_strain:.0f} % to lift it off the mold, "
            "or costs more than the contact it saves (the flap is about to be rolled)"
        )
    held = np.array([n for gp, _ in holds for n in problem.grasp_points[gp].nodes])
    rc = np.argwhere(colliding)
    far = np.hypot(rc[:, None, 0] - held[None, :, 0], rc[:, None, 1] - held[None, :, 1]).min(1)
    if np.median(far) > 3.0:
        return (
            f"most of them lie over {np.median(far):.0f} links from both grippers, where "
            "two grippers give the free ply no support - stages that leave long free edges "
            "(rings about the seed most of all) need other stages: try "
            "expert.band_origin: partition, stage polygons or more stages"
        )
    at_top = [gp for gp, yz in holds if yz[1] >= s.max_height_m - 1e-9]
    if at_top:
        return (
            f"grasp location at the height limit ({s.max_height_m * 1e3:.0f} mm): the free "
            "ply sags onto the mold between the grippers; raise the limit or add stages"
        )
    return (
        "lifting further stretches the ply (the energy rises faster than contact falls); "
        "the flap is too long for two grippers - add stages or allow other edges"
    )
