"""Re-plan a plan bundle for the mold's measured pose: the same tasks, the robots where they stand.

Solves every robot's waypoints again from its planned joints at its base pose in the measured
mold frame, re-checks what placement checks and re-times the motions. It never searches for
placements or grasps: a mold that moved too far is refused, naming robot and waypoints.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plans.errors import InfeasibleError, LayupError
from plans.motion.bundle import load_bundle, manifest, plan_knots, write_bundle
from plans.motion.schedule import ROBOTS, plan_motion
from plans.placement.anytime import SearchResult
from plans.placement.cell import (
    PLACED_ARM_CLEARANCE_M,
    ArmCollision,
    CellPlacement,
    RobotPlacement,
    grasping_tasks,
    keep_clear,
    standing_arm,
)
from plans.placement.exact import ExactEvaluator
from plans.placement.tasks import drape_task, placement_roller
from plans.placement.types import Evaluation, Placement
from plans.robot.tools import Gripper

#: Largest tilt (deg) of the measured mold that a re-plan drops as noise: robots stand on the
#: floor (planar placements), so a mold tilted more than this needs levelling, not a re-plan.
MAX_TILT_DEG = 0.5
#: Files of a bundle that do not depend on where the robots stand, copied as they are.
_UNCHANGED = ("drape.npz", "grasp.json", "drape.png", "grasp.png", "energy.png")
#: How a failed IK constraint is named in a refusal.
_KIND = {
    "position": "reach/IK",
    "orientation": "reach/IK",
    "tolerance_cone": "reach/IK",
    "singularity": "reach/IK (singularity)",
    "continuity": "reach/IK (continuity)",
    "transition_velocity": "joint speed",
    "velocity": "joint speed",
    "force": "torque",
    "joint_limits": "joint limit",
    "collision": "collision with the mold",
}


@dataclass(frozen=True)
class ReplanReport:
    """What a re-plan did and how long it took.

    Attributes:
        out: the re-planned bundle's folder.
        source: the bundle it was re-planned from.
        T_nominal_measured: the mold's displacement the bundle is planned for (4, 4): the
            measured one with its tilt dropped (x, y, z and yaw about z).
        tilt_deg: ``(roll, pitch)`` of the measured displacement, dropped (deg).
        times_s: seconds per phase: ``load``, ``tasks``, ``ik``, ``arms``, ``motion``,
            ``write`` and ``total``.
        max_joint_change_rad: per robot, the largest change of a joint at a waypoint from
            the planned configuration (rad).
        cycle_time_before_s: the source bundle's cycle time (s).
        cycle_time_after_s: the re-planned bundle's (s).
        min_arm_clearance_m: smallest clearance between two standing arms at any stage (m).
    """

    out: Path
    source: Path
    T_nominal_measured: np.ndarray
    tilt_deg: tuple[float, float]
    times_s: dict[str, float]
    max_joint_change_rad: dict[str, float]
    cycle_time_before_s: float
    cycle_time_after_s: float
    min_arm_clearance_m: float

    def summary(self) -> dict:
        """JSON-friendly figures (mm, degrees, s)."""
        x, y, z, yaw = planar_offset(self.T_nominal_measured)
        return {
            "out": str(self.out),
            "source": str(self.source),
            "offset": {
                "x_mm": round(x * 1e3, 3),
                "y_mm": round(y * 1e3, 3),
                "z_mm": round(z * 1e3, 3),
                "yaw_deg": round(math.degrees(yaw), 4),
            },
            "tilt_dropped_deg": {
                "roll": round(self.tilt_deg[0], 4),
                "pitch": round(self.tilt_deg[1], 4),
            },
            "times_s": {k: round(v, 3) for k, v in self.times_s.items()},
            "max_joint_change_deg": {
                k: round(math.degrees(v), 3) for k, v in self.max_joint_change_rad.items()
            },
            "cycle_time_before_s": round(self.cycle_time_before_s, 3),
            "cycle_time_after_s": round(self.cycle_time_after_s, 3),
            "min_arm_clearance_mm": round(self.min_arm_clearance_m * 1e3, 2),
        }


def planar_offset(T: np.ndarray) -> tuple[float, float, float, float]:
    """``(x, y, z, yaw)`` of a pose (m, rad): its translation and its heading about z."""
    T = np.asarray(T, float)
    return float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), math.atan2(T[1, 0], T[0, 0])


def _xy_yaw_z(T: np.ndarray) -> tuple[float, float, float, float]:
    """:class:`Placement`'s arguments for a pose on the floor."""
    x, y, z, yaw = planar_offset(T)
    return x, y, yaw, z


def floor_displacement(
    T_nominal_measured: np.ndarray, max_tilt_deg: float = MAX_TILT_DEG
) -> tuple[np.ndarray, tuple[float, float]]:
    """The mold's displacement with its tilt dropped, and the tilt ``(roll, pitch)`` (deg).

    The robots stand on the floor (planar placements), so only a displacement in the
    floor's plane keeps them standing where they are: x, y, z and the yaw about z are kept,
    roll and pitch (ZYX angles) dropped as measurement noise.

    Raises:
        LayupError: not a rigid 4x4 transform.
        InfeasibleError: the mold is tilted more than ``max_tilt_deg``.
    """
    T = np.asarray(T_nominal_measured, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise LayupError(f"T_nominal_measured must be a finite 4x4 transform, got {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
        raise LayupError("T_nominal_measured must be a rigid transform (its rotation is not)")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise LayupError("T_nominal_measured's last row must be 0 0 0 1")
    roll = math.degrees(math.atan2(R[2, 1], R[2, 2]))
    pitch = math.degrees(math.asin(float(np.clip(-R[2, 0], -1.0, 1.0))))
    tilt = math.degrees(math.acos(float(np.clip(R[2, 2], -1.0, 1.0))))
    if tilt > max_tilt_deg:
        raise InfeasibleError(
            f"the measured mold is tilted {tilt:.2f} deg (roll {roll:.2f} deg, pitch "
            f"{pitch:.2f} deg), more than the {max_tilt_deg:g} deg a re-plan drops: the robots "
            "stand on the floor; level the mold and register again"
        )
    return Placement(*_xy_yaw_z(T)).T_mold_robot, (roll + 0.0, pitch + 0.0)


def _job(man: dict):
    """The bundle's job (its hashes were checked by :func:`load_bundle`)."""
    from plans.job import builtin_job, load_job

    src = man["job"]["source"]
    return builtin_job(src.split(":", 1)[1]) if src.startswith("builtin:") else load_job(src)


def _planned(jp: dict, name: str, task) -> Evaluation:
    """A robot's planned evaluation as ``joint_paths.npz`` holds it (configurations, TCPs).

    Its base pose too, unrounded (the manifest's is rounded to a nanometre).
    """
    n = len(task.T_mold_waypoints)
    try:
        T_mold_robot = np.asarray(jp[f"{name}_T_mold_robot"], float)
        q = tuple(np.asarray(jp[f"{name}_path_{k}"], float) for k in range(n))
        tcps = tuple(np.asarray(jp[f"{name}_tcp_{k}"], float) for k in range(n))
        variants = tuple(int(v) for v in jp[f"{name}_variants"])
    except KeyError as exc:
        raise LayupError(f"joint_paths.npz has no {exc.args[0]} for {n} paths of {name}") from None
    if len(variants) != n or any(np.isnan(Q).any() for Q in q):
        raise LayupError(f"joint_paths.npz: {name}'s paths are not a verified placement's")
    total = task.n_waypoints
    placement = Placement(*_xy_yaw_z(T_mold_robot))
    return Evaluation(placement, True, total, total, (), q, 0.0, 0.0, 0.0, 0.0, variants, tcps)


def _refusal(name: str, ev: Evaluation, task, shown: int = 4) -> str:
    """One phrase naming a robot's failing waypoints and their constraints."""
    kinds = Counter(_KIND.get(f.constraint, f.constraint) for f in ev.failures)
    what = "strokes" if task.continuous else "grasp locations"
    n_paths = len(task.T_mold_waypoints) if task.continuous else task.n_waypoints
    failing = len({f.path for f in ev.failures}) if task.continuous else len(ev.failures)
    where = []
    for f in ev.failures[:shown]:
        if task.continuous:
            at = f"stroke {f.path} waypoint {f.waypoint}"
        else:
            at = f"location {f.waypoint + 1} (stage {task.waypoint_stages[f.waypoint][0]})"
        where.append(f"{at}: {_KIND.get(f.constraint, f.constraint)} ({f.detail})")
    more = f"; and {len(ev.failures) - shown} more" if len(ev.failures) > shown else ""
    cons = ", ".join(f"{k} x{n}" for k, n in kinds.most_common())
    return (f"{name}: {failing} of {n_paths} {what} fail ({cons}): " + "; ".join(where)
            + more)  # fmt: skip


def _arm_refusal(name: str, failure, others: list[str], clearance_m: float) -> str:
    stage, c = failure if failure is not None else (0, math.nan)
    gap = f"{c * 1e3:.0f} mm" if c >= 0.0 else f"overlapping by {-c * 1e3:.0f} mm"
    return (
        f"{name}: arm-arm clearance to the {' and '.join(others)} arm fails at stage {stage}: "
        f"{gap}, needs {clearance_m * 1e3:.0f} mm"
    )


def _changes(planned: Evaluation, ev: Evaluation) -> float:
    return max(float(np.abs(a - b).max()) for a, b in zip(planned.q, ev.q, strict=True))


def _write_atomic(out: Path, fill: Callable[[Path], None]) -> None:
    """Fill a scratch folder beside ``out``, then put it in ``out``'s place.

    ``out`` must be absent, empty or a plan bundle (it holds ``plan.json``), which is then
    replaced as a whole; on any error nothing of the new bundle is left and ``out`` is as it
    was.
    """
    _check_out(out)
    old = None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    except OSError as exc:
        raise LayupError(f"cannot write a bundle to '{out}': {exc}") from None
    try:
        fill(tmp)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}-old-", dir=out.parent))
            old.rmdir()
            out.rename(old)
        tmp.rename(out)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not out.exists():
            old.rename(out)
        if isinstance(exc, OSError):
            raise LayupError(f"cannot write a bundle to '{out}': {exc}") from None
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _check_out(out: Path) -> None:
    """Refuse an ``out`` that a bundle may not replace."""
    if out.exists() and not out.is_dir():
        raise LayupError(f"'{out}' exists and is not a folder; choose another path")
    if out.is_dir() and any(out.iterdir()) and not (out / "plan.json").is_file():
        raise LayupError(f"'{out}' is a folder that is not a plan bundle; choose another path")


def replan_bundle(
    src: str | Path,
    T_nominal_measured: np.ndarray,
    out: str | Path,
    *,
    workers: int = 2,
    log: Callable[[str], None] | None = None,
    max_tilt_deg: float = MAX_TILT_DEG,
    pictures: bool = False,
) -> ReplanReport:
    """Re-plan the bundle ``src`` for the mold standing displaced by ``T_nominal_measured``.

    The robots do not move in the world; in the measured mold frame each stands at
    ``inv(T_nominal_measured) @ T_mold_robot`` (with the tilt dropped, so on the floor).
    There every robot's waypoints are solved again from the planned joints (same tasks,
    TCPs and frame variants; :meth:`ExactEvaluator.evaluate_warm`), under every constraint
    placement checks: IK tolerances, joint limits, speed and torque, the arm's spheres
    against the mold's distance field, and the clearance between arms at every stage
    (a grasping arm's locations may be re-solved with the elbow elsewhere, as placement
    does). The motions are then timed again (:func:`plans.motion.schedule.plan_motion`, the
    job's roller speed) and the bundle is written to ``out``, whole or not at all.

    The manifest gains ``registration``: ``T_nominal_measured`` (the displacement planned
    for, 4x4; execution puts the mold at ``T_world_mold_nominal @ T_nominal_measured``),
    ``measured`` (the displacement as given), ``tilt_dropped_deg``, ``source_bundle`` and
    ``replan_s``. A source that was itself re-planned is re-planned from its robots' poses
    and joints, for a displacement still from the nominal pose (its grasp tasks are built
    beside its draping arm, as planning builds them beside the planned one).

    Args:
        src: the plan bundle (as ``layup plan`` writes it).
        T_nominal_measured: the measured mold frame in the nominal mold frame (4, 4), m.
        out: the re-planned bundle's folder: absent, empty or a plan bundle (replaced;
            may be ``src``).
        workers: processes the strokes are timed on.
        log: called with a short line as each phase starts.
        max_tilt_deg: largest tilt of the mold (its z axis from the vertical) dropped as
            noise (deg).
        pictures: also draw ``layout.png`` and ``timeline.png`` (a second or two); the
            pictures that do not depend on the placement are copied either way, the others
            left out.

    Returns:
        The report (times per phase, joint changes, cycle times).

    Raises:
        InfeasibleError: the mold is tilted, or a robot no longer verifies at its pose (one
            line: robot, waypoints, constraint), or a motion cannot be planned; nothing is
            written.
        LayupError: the bundle cannot be read, ``out`` is a file or a folder that is not a
            bundle (checked first), or it cannot be written.
    """
    say = log or (lambda msg: None)
    t_start = t = time.perf_counter()
    times: dict[str, float] = {}

    def lap(key: str) -> None:
        nonlocal t
        now = time.perf_counter()
        times[key] = now - t
        t = now

    src, out = Path(src), Path(out)
    T_used, tilt = floor_displacement(T_nominal_measured, max_tilt_deg)
    _check_out(out)
    say("reading the bundle")
    from plans.drape.result import DrapeResult

    bundle = load_bundle(src)
    man = bundle.manifest
    before = man.get("registration", {}).get("T_nominal_measured")
    T_before = np.eye(4) if before is None else np.asarray(before, float)
    # The source's robots stand at T_before in the nominal frame; move them into T_used's
    # (not at all for the source's own displacement, which a product leaves 1e-16 off).
    T_move = np.linalg.inv(T_used) @ T_before
    if np.abs(T_move - np.eye(4)).max() < 1e-12:
        T_move = np.eye(4)
    job = _job(man)
    mold = job.mold.load()
    field = mold.distance_field()
    try:
        result = DrapeResult.load(src / "drape.npz")
        grasp_json = json.loads((src / "grasp.json").read_text())
        with np.load(src / "joint_paths.npz") as z:
            jp = {k: np.array(z[k]) for k in z.files}
        placed_json = json.loads((src / "placements.json").read_text())
    except (OSError, ValueError) as exc:
        raise LayupError(f"plan bundle '{src}': cannot read its plan files: {exc}") from None
    lap("load")

    say("rebuilding the robots' tasks")
    roller, gripper = placement_roller(), Gripper()
    tools = {"drape": roller, "grasp1": gripper, "grasp2": gripper}
    p = job.process
    tasks = {"drape": drape_task(result.paths, field, roller, p.roller_speed_mps, p.drape_force_n)}
    planned = {"drape": _planned(jp, "drape", tasks["drape"])}
    collide = ArmCollision(PLACED_ARM_CLEARANCE_M)
    # The grasp tasks were built beside the draping arm as planned (its keep-out turns each
    # location's approach): rebuild them so, in the source's mold frame.
    drape_arm, _ = standing_arm(planned["drape"], tasks["drape"], roller, [], collide, True)
    from plans.grasp.approach import ArmKeepout

    grasp_tasks, _ = grasping_tasks(result, field, gripper, grasp_json,
                                    ArmKeepout(*drape_arm, PLACED_ARM_CLEARANCE_M))  # fmt: skip
    tasks |= grasp_tasks
    for name in ("grasp1", "grasp2"):
        planned[name] = _planned(jp, name, tasks[name])
    lap("tasks")

    say("solving every robot's waypoints at its pose in the measured mold frame")
    evaluators, evs, refusals = {}, {}, []
    for k, name in enumerate(ROBOTS):
        where = planned[name].placement
        if not np.array_equal(T_move, np.eye(4)):
            where = Placement(*_xy_yaw_z(T_move @ where.T_mold_robot))
        evaluators[name] = ExactEvaluator(tasks[name], tools[name], field, seed=k)
        ev = evaluators[name].evaluate_warm(where, planned[name])
        evs[name] = ev
        if not ev.verified:
            refusals.append(_refusal(name, ev, tasks[name]))
    if refusals:
        raise InfeasibleError(_refused(T_used, refusals))
    lap("ik")

    say("checking the arms' clearance at every stage")
    arms, keepouts, clear = [], [], math.inf
    for k, name in enumerate(ROBOTS):
        ev = evs[name]
        if arms:
            rng = np.random.default_rng([0, k])
            got, failure = keep_clear(ev, evaluators[name], tools[name], arms, keepouts, collide,
                                      True, rng)  # fmt: skip
            if got is None:
                refusals.append(_arm_refusal(name, failure, list(ROBOTS[:k]),
                                             collide.clearance_m))  # fmt: skip
                break
            ev = evs[name] = got
        arm, worst = standing_arm(ev, tasks[name], tools[name], arms, collide, True)
        clear = min(clear, worst)
        arms.append(arm)
        keepouts.append(ArmKeepout(*arm, PLACED_ARM_CLEARANCE_M))
    if refusals:
        raise InfeasibleError(_refused(T_used, refusals))
    lap("arms")

    say("timing the motions of all three robots")
    robots = tuple(
        RobotPlacement(name, tasks[name], evs[name],
                       SearchResult(evs[name], True, (evs[name],), (None,), None, 0, 0.0,
                                    evs[name].time_s),
                       "roller" if name == "drape" else "gripper")
        for name in ROBOTS
    )  # fmt: skip
    xy = [r.evaluation.placement.xy for r in robots]
    base = min(float(np.linalg.norm(xy[i] - xy[j])) for i in range(3) for j in range(i + 1, 3))
    cell = CellPlacement(robots, clear, base, times["tasks"])
    try:
        motion = plan_motion(mold, result, cell, grasp_json, p.roller_speed_mps, workers=workers)
    except InfeasibleError as exc:
        raise InfeasibleError(
            f"{_refused(T_used, [])}: the motions cannot be planned: {exc}"
        ) from None
    knots = plan_knots(motion)
    lap("motion")

    say(f"writing {out}")
    changes = {n: _changes(planned[n], evs[n]) for n in ROBOTS}
    x, y, z, yaw = planar_offset(T_used)

    def fill(folder: Path) -> None:
        from plans.placement.output import save_joint_paths, save_placements

        for f in _UNCHANGED:
            if (src / f).is_file():
                shutil.copy2(src / f, folder / f)
        save_joint_paths(cell, folder / "joint_paths.npz")
        save_placements(cell, folder / "placements.json")
        fresh = json.loads((folder / "placements.json").read_text())
        # What the search found stays the source's; the poses and figures are new.
        kept = ("layout", "retries", "dropped_locations", "time_to_first_s", "samples_tried")
        keep = {k: placed_json[k] for k in kept if k in placed_json}
        (folder / "placements.json").write_text(json.dumps(fresh | keep, indent=1))
        block = {
            # Unrounded: a bundle re-planned again starts from exactly this displacement.
            "T_nominal_measured": T_used.tolist(),
            "measured": np.asarray(T_nominal_measured, float).tolist(),
            "offset": {"x_mm": round(x * 1e3, 4), "y_mm": round(y * 1e3, 4),
                       "z_mm": round(z * 1e3, 4), "yaw_deg": round(math.degrees(yaw), 5)},
            "tilt_dropped_deg": {"roll": round(tilt[0], 5), "pitch": round(tilt[1], 5)},
            "source_bundle": str(src.resolve()),
            "cycle_time_planned_s": man["cycle_time_s"],
            "max_joint_change_rad": {n: round(v, 6) for n, v in changes.items()},
            "replan_s": round(time.perf_counter() - t_start, 3),
        }  # fmt: skip
        extra = {"planning_s": man.get("planning_s", {}), "registration": block}
        new = manifest(job, mold, motion, extra)
        write_bundle(folder, new, knots)
        if pictures:
            from plans.motion.plots import plot_timeline
            from plans.placement.output import plot_layout

            plot_layout(mold, result, cell, folder / "layout.png")
            plot_timeline(new["schedule"], new["cycle_time_s"], folder / "timeline.png")

    _write_atomic(out, fill)
    lap("write")
    times["total"] = time.perf_counter() - t_start
    return ReplanReport(
        out=out,
        source=src,
        T_nominal_measured=T_used,
        tilt_deg=tilt,
        times_s=times,
        max_joint_change_rad=changes,
        cycle_time_before_s=float(man["cycle_time_s"]),
        cycle_time_after_s=float(motion.cycle_time_s),
        min_arm_clearance_m=clear,
    )


def _refused(T_used: np.ndarray, refusals: list[str]) -> str:
    x, y, _, yaw = planar_offset(T_used)
    head = (f"no re-plan for the mold moved by ({x * 1e3:.1f} mm, {y * 1e3:.1f} mm, "
            f"{math.degrees(yaw):.2f} deg)")  # fmt: skip
    return head if not refusals else f"{head}: " + " | ".join(refusals)
