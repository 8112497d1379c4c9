"""One schedule for the three robots of a placed cell, on one clock (Sec. 4.1, 6.2).

Per stage, the grasping robots first do what the grasp plan says (grasp, hold, reposition,
regrasp, release) while the draping robot waits at a safe pose off the ply; then the draping
robot rolls the stage's strokes while they hold. Motions between strokes lift off along the
surface normal, move over and descend, as Ruckig legs checked against the mold.
"""

from __future__ import annotations

import functools
import logging
import math
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from plans.errors import InfeasibleError, LayupError
from plans.motion.legs import Piece, dwell, leg
from plans.motion.limits import MotionLimits
from plans.motion.rrt import rrt_connect
from plans.motion.stroke import TimedStroke, densify_stroke, refine_stroke, time_stroke
from plans.placement.exact import ExactEvaluator, placement_spheres
from plans.placement.tasks import placement_roller
from plans.robot.ik import IkTarget
from plans.robot.model import Iiwa14
from plans.robot.tools import Gripper

if TYPE_CHECKING:
    from plans.drape.result import DrapeResult
    from plans.mold import Mold
    from plans.placement.cell import CellPlacement


log = logging.getLogger(__name__)

#: Lift of the roller off the surface before moving between strokes, along the normal (m).
LIFT_M = 0.03
#: Largest joint move (rad) to a pose a few centimetres off the surface or the ply edge.
MAX_OFF_STEP_RAD = 0.5
#: How far the gripper backs out of the ply edge along its approach axis (m).
RETREAT_M = 0.06
#: Height above the mold's highest point that motions go over when the direct way is blocked (m).
OVER_M = (0.08, 0.16)
#: The draping robot's wait pose: this far outside the mold's footprint towards its base and
#: this high above the mold's top (m).
WAIT_OUT_M = 0.10
WAIT_UP_M = 0.15
#: Largest horizontal distance of the safe pose from the robot's base axis (m).
PARK_REACH_M = 0.45
#: How far the roller may tilt from pointing straight down at the wait pose (rad).
WAIT_CONE_RAD = math.radians(45.0)
#: Gripper actions (s): jaws closing or opening, and the air-jet pulse that frees the ply.
GRIPPER_CLOSE_S = 0.5
GRIPPER_OPEN_S = 0.4
AIR_JET_S = 0.3
#: Speed at which a held ply is carried to its next location (m/s).
CARRY_SPEED_MPS = 0.05
# A carry that cannot go straight in joint space follows the gripper's straight line in
# steps this long (m, rad): the held edge moves as a person would carry it.
CARRY_STEP_M = 0.03
CARRY_STEP_RAD = math.radians(10.0)
#: Largest distance of a regrasp's slide from the straight legs that make it (m): well within
#: the open fingers' half gap (20 mm), so the edge stays between them.
SLIDE_CHORD_M = 0.003
#: Largest motion of any sphere between two collision samples of a leg (m).
SAMPLE_STEP_M = 0.002
#: Distance from any joint axis that bounds every sphere's lever (m): link 1 to the tool tip.
LEVER_M = 1.4

ROBOTS = ("drape", "grasp1", "grasp2")
#: The arm straight up over its base: the last way through when a move changes branch.
UPRIGHT = np.zeros(7)
#: Clearance kept between the spheres of two arms along every motion (m); the placement keeps
#: 20 mm between the poses they stand still in.
ARM_CLEARANCE_M = 0.01


class Obstacles:
    """Spheres of arms that stand still while another moves, in the mold frame.

    Args:
        centres: sphere centres (k, 3) (m).
        radii: their radii (k,) (m).
        owners: the arm each sphere belongs to (k names), for messages.
    """

    def __init__(self, centres: np.ndarray, radii: np.ndarray, owners=None) -> None:
        self.centres = np.asarray(centres, float).reshape(-1, 3)
        self.radii = np.asarray(radii, float).reshape(-1)
        names = owners if owners is not None else ["another arm"] * len(self.radii)
        self.owners = np.asarray(names)


@dataclass
class Timeline:
    """One robot's pieces on the shared clock, back to back from t = 0.

    Attributes:
        name: ``drape``, ``grasp1`` or ``grasp2``.
        pieces: ``(t0_s, stage, piece)`` in time order.
        q_home: where it stands at t = 0 (7,).
    """

    name: str
    q_home: np.ndarray
    pieces: list[tuple[float, int, Piece]] = field(default_factory=list)

    @property
    def end_s(self) -> float:
        """When its last piece ends (s)."""
        if not self.pieces:
            return 0.0
        t0, _, p = self.pieces[-1]
        return t0 + p.duration_s

    @property
    def q_end(self) -> np.ndarray:
        """Where its last piece ends (7,)."""
        return self.pieces[-1][2].q1 if self.pieces else self.q_home

    def add(self, stage: int, piece: Piece) -> None:
        """Append a piece, starting where and when the last one ends."""
        if not np.allclose(piece.q0, self.q_end, atol=1e-9):
            gap = float(np.abs(piece.q0 - self.q_end).max())
            raise LayupError(
                f"{self.name}: {piece.label} starts {gap:.3g} rad from where the robot is"
            )
        if piece.duration_s > 0.0:
            self.pieces.append((self.end_s, int(stage), piece))

    def wait_until(self, t_s: float, stage: int, action: str) -> None:
        """Stand still until ``t_s``."""
        if t_s > self.end_s + 1e-12:
            self.add(stage, dwell(self.q_end, t_s - self.end_s, action, action))


@dataclass(frozen=True)
class GripperEvent:
    """A gripper command at a time of the schedule.

    Attributes:
        robot: ``grasp1`` or ``grasp2``.
        stage: the stage it belongs to.
        t_s: when it starts (s).
        command: ``open``, ``close`` or ``air_jet``.
        duration_s: how long the schedule gives it (s).
    """

    robot: str
    stage: int
    t_s: float
    command: str
    duration_s: float


@dataclass
class MotionPlan:
    """The cell's motions for one ply.

    Attributes:
        timelines: per robot name, its timeline.
        events: gripper commands in time order.
        strokes: the timed drape strokes, by stroke index.
        cycle_time_s: when the last robot stops (s).
        limits: the limits it was planned under.
        speed_cap_mps: the roller speed cap (m/s).
        T_mold_robot: per robot, its base in the mold frame (4, 4).
        tools: per robot, its tool object.
        phase_s: planning time of the motion (s).
        lifts_skipped: strokes after which the roller could not lift straight along the normal
            (joints on their limits, or the lift too near a grasping arm) and leaves the
            surface by the next move.
        regrasps: how each regrasp is made, ``{robot, stage, how}``: ``slide`` (the open
            fingers slide along the edge, the ply supported) or ``let go`` (open, back out,
            take the new point where it was planned; ``why`` says why it does not slide).
    """

    timelines: dict[str, Timeline]
    events: list[GripperEvent]
    strokes: dict[int, TimedStroke]
    cycle_time_s: float
    limits: MotionLimits
    speed_cap_mps: float
    T_mold_robot: dict[str, np.ndarray]
    tools: dict[str, object]
    phase_s: float = 0.0
    lifts_skipped: tuple[int, ...] = ()
    regrasps: tuple[dict, ...] = ()

    def schedule(self) -> list[dict]:
        """``{stage, robot, action, t0_s, t1_s}`` entries, consecutive equal actions merged.

        Each stroke is an entry of its own (``roll``, with its ``stroke`` index).
        """
        out: list[dict] = []
        for name in ROBOTS:
            last = None
            for t0, stage, p in self.timelines[name].pieces:
                t1 = t0 + p.duration_s
                if p.kind != "stroke" and last is not None and "stroke" not in last \
                        and (last["stage"], last["action"]) == (stage, p.action) \
                        and abs(last["t1_s"] - t0) < 1e-9:  # fmt: skip
                    last["t1_s"] = t1
                    continue
                last = {"stage": stage, "robot": name, "action": p.action, "t0_s": t0, "t1_s": t1}
                if p.kind == "stroke":
                    last["stroke"] = int(p.stroke.stroke.index)
                out.append(last)
        out.sort(key=lambda e: (e["t0_s"], ROBOTS.index(e["robot"])))
        for e in out:
            e["t0_s"], e["t1_s"] = round(e["t0_s"], 6), round(e["t1_s"], 6)
        return out


class _Arm:
    """IK and collision tests of one placed robot, for the motion planner."""

    def __init__(self, name: str, task, evaluation, tool, field, T_mold_robot: np.ndarray):
        self.name = name
        self.tool = tool
        self.field = field
        self.T_mold_robot = T_mold_robot
        self.evaluator = ExactEvaluator(task, tool, field)
        self.ik = self.evaluator._ik(evaluation.placement, 0)
        self.robot: Iiwa14 = self.evaluator.robot
        self.spheres = placement_spheres(self.robot, tool)
        # The roller's contact spheres sit inside it, so that rolling is no collision; off
        # the surface it is tested at its true radius.
        sp = self.spheres.spheres
        self.true_radii = sp.radii + getattr(tool, "contact_allowance_m", 0.0) * sp.contact

    def clearance(
        self, Q: np.ndarray, obstacles: Obstacles | None = None, off_surface: bool = False
    ) -> np.ndarray:
        """Smallest clearance (m) at every row of ``Q`` (n, 7).

        Of every sphere to the mold (the roller at its true radius when ``off_surface``, at
        the planner's contact radius otherwise), and to the other arms' spheres less
        :data:`ARM_CLEARANCE_M`.
        """
        p = self.mold_spheres(Q)  # (n, m, 3)
        radii = self.true_radii if off_surface else self.spheres.spheres.radii
        flat = p.reshape(-1, 3)
        d = np.asarray(self.field.distance(flat), dtype=float).reshape(p.shape[:2])
        c = (d - radii).min(axis=1)
        if obstacles is None or not len(obstacles.radii):
            return c
        # Every pair, exactly: |a - b|^2 = |a|^2 + |b|^2 - 2 a.b in one product.
        o = obstacles.centres
        d2 = (flat * flat).sum(1)[:, None] + (o * o).sum(1)[None, :] - 2.0 * flat @ o.T
        gap = (np.sqrt(np.maximum(d2, 0.0)) - obstacles.radii).min(axis=1)
        gap = gap.reshape(p.shape[:2]) - self.spheres.spheres.radii  # within the margin
        return np.minimum(c, gap.min(axis=1) - ARM_CLEARANCE_M)

    def blocker(self, q: np.ndarray, obstacles: Obstacles | None = None,
                off_surface: bool = False) -> str:  # fmt: skip
        """What sets the clearance at ``q``: the mold or which standing arm, by which link."""
        p = self.mold_spheres(q)[0]
        sp = self.spheres.spheres
        radii = self.true_radii if off_surface else sp.radii
        c_mold = np.asarray(self.field.distance(p), dtype=float) - radii
        k = int(np.argmin(c_mold))
        best, what = float(c_mold[k]), f"the mold (its link {sp.link[k]})"
        if obstacles is not None and len(obstacles.radii):
            gap = np.linalg.norm(p[:, None] - obstacles.centres[None], axis=2)
            gap = gap - obstacles.radii[None] - sp.radii[:, None] - ARM_CLEARANCE_M
            i, j = np.unravel_index(int(np.argmin(gap)), gap.shape)
            if gap[i, j] < best:
                what = f"{obstacles.owners[j]} (its link {sp.link[i]})"
        return what

    def line_blocker(self, q0, q1, obstacles: Obstacles | None = None,
                     off_surface: bool = False) -> str:  # fmt: skip
        """:meth:`blocker` where the joint-space line from q0 to q1 is least clear."""
        f = np.linspace(0.0, 1.0, 65)[:, None]
        Q = q0 + f * (q1 - q0)
        k = int(np.argmin(self.clearance(Q, obstacles, off_surface)))
        return f"{self.blocker(Q[k], obstacles, off_surface)}, {f[k, 0]:.0%} of the way"

    def mold_spheres(self, Q: np.ndarray) -> np.ndarray:
        """Sphere centres (n, m, 3) in the mold frame at every row of ``Q`` (n, 7)."""
        T = self.T_mold_robot
        return self.spheres.centers_batch(np.atleast_2d(Q)) @ T[:3, :3].T + T[:3, 3]

    def line_clear(
        self,
        q0: np.ndarray,
        q1: np.ndarray,
        obstacles: Obstacles | None = None,
        off_surface: bool = False,
    ) -> tuple[bool, float]:
        """Whether the joint-space line from q0 to q1 keeps clear of mold and other arms.

        Every sphere off the mold and :data:`ARM_CLEARANCE_M` from the ``obstacles`` (other
        arms standing still).

        Returns ``(clear, smallest sampled clearance (m))``. A sphere moves at most
        ``LEVER_M`` per radian of any joint, so the clearance along the line is Lipschitz in
        the line parameter with ``L = LEVER_M * sum|q1 - q0|``, and an interval between two
        samples of clearance ``c_a, c_b`` is proven clear when ``c_a + c_b >= L * width``.
        Intervals not proven are halved until they are, or until a sample touches the mold
        or the interval is narrower than :data:`SAMPLE_STEP_M` of sphere motion.
        """
        lip = LEVER_M * float(np.abs(q1 - q0).sum())
        # A short move at once at the final spacing (one batch beats a few small ones), a
        # long one on a coarse grid first.
        n = int(np.clip(math.ceil(lip / SAMPLE_STEP_M), 1, 48)) + 1
        f = np.linspace(0.0, 1.0, n)
        c = self.clearance(q0 + f[:, None] * (q1 - q0), obstacles, off_surface)
        worst = float(c.min())
        todo = [(f[i], f[i + 1], c[i], c[i + 1]) for i in range(n - 1)]
        while todo and worst >= 0.0:
            todo = [t for t in todo if t[2] + t[3] < lip * (t[1] - t[0])]
            todo = [t for t in todo if lip * (t[1] - t[0]) > SAMPLE_STEP_M]
            if not todo:
                break
            mids = np.array([0.5 * (a + b) for a, b, _, _ in todo])
            cm = self.clearance(q0 + mids[:, None] * (q1 - q0), obstacles, off_surface)
            worst = min(worst, float(cm.min()))
            todo = [x for (a, b, ca, cb), m, cmid in zip(todo, mids, cm, strict=True)
                    for x in ((a, m, ca, cmid), (m, b, cmid, cb))]  # fmt: skip
        return worst >= 0.0, worst

    def tcp_pose(self, q: np.ndarray, T_flange_tcp: np.ndarray) -> np.ndarray:
        """``T_mold_tcp`` (4, 4) at ``q``."""
        return self.T_mold_robot @ self.robot.fk(q) @ T_flange_tcp

    def solve(
        self, T_mold_tcp: np.ndarray, T_flange_tcp: np.ndarray, q_guess, what: str,
        cone_rad: float | None = None,
    ):  # fmt: skip
        """A collision-free configuration with the TCP at a pose, or raise.

        The full pose, or with ``cone_rad`` the TCP's y axis on the pose's and its z axis
        within that angle of the pose's.
        """
        T_robot_mold = np.linalg.inv(self.T_mold_robot)
        target = IkTarget(T_robot_mold @ T_mold_tcp, T_flange_tcp, cone_rad)
        r = self.ik.solve(target, q_guess)
        if not r.success:
            v = r.violations[0]
            raise InfeasibleError(
                f"{self.name}: no configuration for {what}: {v.constraint.value} ({v.detail})"
            )
        return r.q


def _off(arm: _Arm, T, T_tcp, q_near, distance_m: float, cone_rad: float, what: str):
    """The TCP moved back along its own z axis, off the surface or out of the ply edge.

    ``(q, T_mold_tcp)``: ``distance_m`` back with the same orientation, or within the
    task's cone, or within :data:`WAIT_CONE_RAD`; farther back (up to twice) where the tool at
    its true size still touches the mold there, less far (down to half) where the arm cannot
    reach that far.
    """
    last = None
    for d in (distance_m, 1.5 * distance_m, 2.0 * distance_m, 0.75 * distance_m,
              0.5 * distance_m):  # fmt: skip
        T_off = _shifted(T, -d * T[:3, 2])
        # Off the surface the orientation matters less: the task's cone, then a wide one.
        for cone in (None, cone_rad, WAIT_CONE_RAD):
            try:
                # In three steps, each from the last: a continuation stays on the branch
                # where one jump of a few centimetres can land the solver on another.
                q = q_near
                for f in (1 / 3, 2 / 3, 1.0):
                    q = arm.solve(_shifted(T, -f * d * T[:3, 2]), T_tcp, q, what, cone)
            except InfeasibleError as exc:
                last = exc
                continue
            # A few centimetres off needs a small move; a restart that found another branch
            # would swing the arm round on the way, next to the ply.
            off = float(arm.clearance(q[None], None, off_surface=True)[0])
            if np.abs(q - q_near).max() <= MAX_OFF_STEP_RAD and off >= 0.0:
                return q, T_off
            if off < 0.0:  # the roller's sides in a channel narrower than it: higher
                last = InfeasibleError(
                    f"{arm.name}: {what}: {d * 1e3:.0f} mm off, the tool still touches the "
                    f"mold ({-off * 1e3:.1f} mm)"
                )
                continue
            last = InfeasibleError(
                f"{arm.name}: {what} is reached only on another branch of the arm "
                f"({np.abs(q - q_near).max():.2f} rad away)"
            )
    raise last


def _shifted(T: np.ndarray, d_mold: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, 3] = out[:3, 3] + d_mold
    return out


def _raised(T: np.ndarray, z_m: float) -> np.ndarray:
    out = T.copy()
    out[2, 3] = z_m
    return out


@dataclass(frozen=True)
class _Way:
    """What a move needs to find a way: limits, the mold's top, the arms standing still."""

    limits: MotionLimits
    top_m: float
    obstacles: Obstacles | None = None


def _route(
    arm: _Arm,
    tl: Timeline,
    stage: int,
    q_to: np.ndarray,
    T_from: np.ndarray,
    T_to: np.ndarray,
    T_flange_tcp: np.ndarray,
    way: _Way,
    action: str,
    label: str,
    on_surface: bool = False,
) -> None:
    """Move from the timeline's end to ``q_to`` clear of the mold and the standing arms.

    Tried in turn: straight (in joint space); over the top, through poses :data:`OVER_M`
    above the mold's top with the same orientations; a way through free joint space
    (:func:`plans.motion.rrt.rrt_connect`, seeded by the move's label). Each segment is one
    Ruckig leg, from rest to rest. ``T_from`` and ``T_to`` are the TCP poses (mold frame).
    The roller is kept off the mold at its true radius, unless the move starts ``on_surface``
    (a stroke's end without a lift).

    Raises:
        InfeasibleError: no way is clear (names the move and the best clearance seen).
    """
    worst = -math.inf
    q_from = tl.q_end

    def free(a: np.ndarray, b: np.ndarray) -> bool:
        nonlocal worst
        ok, c = arm.line_clear(a, b, way.obstacles, off_surface=not on_surface)
        if not ok:
            worst = max(worst, c)
        return ok

    def take(points) -> None:
        for a, b in zip(points[:-1], points[1:], strict=True):
            tl.add(stage, leg(a, b, way.limits, action, label))

    if free(q_from, q_to):
        take([q_from, q_to])
        return
    for over in OVER_M:
        z = way.top_m + over
        try:
            q_u = arm.solve(_raised(T_from, max(z, T_from[2, 3])), T_flange_tcp, q_from,
                            f"{label} (up)")  # fmt: skip
            q_o = arm.solve(_raised(T_to, max(z, T_to[2, 3])), T_flange_tcp, q_to,
                            f"{label} (over)")  # fmt: skip
        except InfeasibleError:
            continue
        points = [q_from, q_u, q_o, q_to]
        if all(free(a, b) for a, b in zip(points[:-1], points[1:], strict=True)):
            take(points)
            return
    for end, q in (("start", q_from), ("end", q_to)):
        c = float(arm.clearance(q[None], way.obstacles, off_surface=not on_surface)[0])
        if c < 0.0:
            raise InfeasibleError(
                f"{arm.name}: {label} (stage {stage}): its {end} pose is {-c * 1e3:.1f} mm "
                f"too close to {arm.blocker(q, way.obstacles, not on_surface)} (needs "
                f"{ARM_CLEARANCE_M * 1e3:.0f} mm from arms)"
            )
    rng = np.random.default_rng([stage, zlib.crc32(label.encode())])
    lim = way.limits
    try:
        points = rrt_connect(q_from, q_to, free, lim.q_min, lim.q_max, rng)
    except InfeasibleError:
        raise InfeasibleError(
            f"{arm.name}: {label} (stage {stage}) finds no way clear of the mold and the "
            f"other arms: straight, {OVER_M[-1] * 1e3:.0f} mm over the mold or through free "
            f"joint space (best clearance {worst * 1e3:.1f} mm)"
        ) from None
    take(points)


def _park_pose(arm: _Arm, result, T_flange_tcp: np.ndarray, top_m: float, q_guess=None):
    """A robot's safe pose off the ply: beside the mold towards its base, above the mold's top.

    The roller points straight down, the gripper towards the mold and down by 30 degrees,
    within :data:`WAIT_CONE_RAD`; the heading about the vertical is tried as it comes, then
    turned in steps of 30 degrees, and the first pose the arm reaches clear of the mold is
    kept. The draping robot waits here between stages (unless it is in a grasping arm's
    way, see :func:`plan_motion`).
    """
    nodes = result.drape.nodes.reshape(-1, 3)
    base = arm.T_mold_robot[:2, 3]
    centre = nodes[:, :2].mean(axis=0)
    u = (base - centre) / np.linalg.norm(base - centre)
    reach_out = float(((nodes[:, :2] - centre) @ u).max())
    # Beside the ply, and no farther from the base than PARK_REACH_M: close to the robot's
    # own column, out of the way of the other arms.
    out = max(reach_out + WAIT_OUT_M, float((base - centre) @ u) - PARK_REACH_M)
    p = np.array([*(centre + out * u), top_m + WAIT_UP_M])
    T_robot_mold = np.linalg.inv(arm.T_mold_robot)
    last = None
    for turn in np.deg2rad([0.0, 30.0, -30.0, 60.0, -60.0, 90.0]):
        c, s = math.cos(turn), math.sin(turn)
        w = np.array([u[0] * c - u[1] * s, u[0] * s + u[1] * c, 0.0])  # turned way out
        y = np.array([-w[1], w[0], 0.0])
        if isinstance(arm.tool, Gripper):
            down = math.radians(30.0)
            z = -math.cos(down) * w + np.array([0.0, 0.0, -math.sin(down)])
        else:
            z = np.array([0.0, 0.0, -1.0])
        T = np.eye(4)
        T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
        T[:3, 3] = p
        target = IkTarget(T_robot_mold @ T, T_flange_tcp, WAIT_CONE_RAD)
        guess = arm.evaluator.start_guess(target.T_base_target @ np.linalg.inv(T_flange_tcp))
        for g in (q_guess, guess):
            if g is None:
                continue
            r = arm.ik.solve(target, g)
            if r.success:
                return r.q
            last = r.violations[0]
    raise InfeasibleError(
        f"{arm.name}: no configuration for a safe pose {WAIT_OUT_M * 1e3:.0f} mm beside the "
        f"mold and {WAIT_UP_M * 1e3:.0f} mm above it: {last.constraint.value} ({last.detail})"
    )


def plan_motion(
    mold: Mold,
    result: DrapeResult,
    cell: CellPlacement,
    grasp_json: dict,
    speed_cap_mps: float,
    limits: MotionLimits | None = None,
    workers: int = 2,
) -> MotionPlan:
    """Timed motions of all three robots of a placed cell for one ply.

    Args:
        mold: the mold.
        result: the drape result the cell was placed for.
        cell: the :class:`plans.placement.cell.CellPlacement`.
        grasp_json: the grasp plan the grasping robots were placed for (``grasp.json``).
        speed_cap_mps: the roller speed (the job's; at most 50 mm/s, Sec. 4.1).
        limits: joint limits (default the iiwa's, :meth:`MotionLimits.iiwa14`).
        workers: processes the strokes are densified and timed on (each stroke is
            independent; 1 runs them here). The result does not depend on it.

    Raises:
        InfeasibleError: a stroke, leg or pose cannot be planned (named).
    """
    import time

    t_start = time.perf_counter()
    limits = limits or MotionLimits.iiwa14()
    if not 0.0 < speed_cap_mps <= 0.05 + 1e-12:
        raise LayupError(f"roller speed {speed_cap_mps * 1e3:g} mm/s: use 1 to 50 mm/s")
    field = mold.distance_field()
    roller, gripper = placement_roller(), Gripper()
    tools = {"drape": roller, "grasp1": gripper, "grasp2": gripper}
    arms = {}
    for r in cell.robots:
        arms[r.name] = _Arm(r.name, r.task, r.evaluation, tools[r.name], field,
                            r.evaluation.placement.T_mold_robot)  # fmt: skip
    top_m = float(max(p.positions[:, 2].max() for p in result.paths))
    top_m = max(top_m, float(result.drape.nodes[..., 2].max()))

    # --- the draping robot's strokes ------------------------------------------------------
    d = cell.robot("drape")
    da = arms["drape"]
    job = _StrokeJob(d, da, result.paths, mold.surface, roller, limits, speed_cap_mps)
    strokes = dict(enumerate(_map_strokes(job, len(result.paths), workers)))
    first = strokes[0].stroke
    q_wait = _park_pose(da, result, first.T_flange_tcp[0], top_m, first.q[0])

    # --- the grasping robots' configurations per stage --------------------------------------
    n_stages = int(max(p.stage for p in result.paths))
    plans = {}
    slides: dict[str, dict[int, np.ndarray]] = {}
    g_cone = {n: cell.robot(n).task.cone_rad for n in ("grasp1", "grasp2")}
    for gi, name in ((0, "grasp1"), (1, "grasp2")):
        g = cell.robot(name)
        stages = grasp_json["robots_plan"][gi]["stages"]
        rows = [s for s in stages if s.get("location_m") is not None]
        if len(rows) != len(g.evaluation.q[0]):
            raise LayupError(f"{name}: the placement does not match the grasp plan's locations")
        T_tcp = g.task.T_flange_tcp[0][0]
        per_stage = {}
        for i, s in enumerate(rows):
            q_loc = np.asarray(g.evaluation.q[0][i], float)
            T_loc = arms[name].tcp_pose(q_loc, T_tcp)
            q_back, T_back = _off(arms[name], T_loc, T_tcp, q_loc, RETREAT_M, g.task.cone_rad,
                                  f"backing out of grasp location {i + 1}")  # fmt: skip
            per_stage[int(s["stage"])] = (q_loc, T_loc, q_back, T_back)
        actions = {int(s["stage"]): s.get("action", "hold") for s in stages}
        slides[name] = {int(s["stage"]): np.asarray(s["slide_m"], float).reshape(-1, 3)
                        for s in stages if s.get("slide_m")}  # fmt: skip
        plans[name] = (per_stage, actions, T_tcp)

    # The grasping robots start and end upright over their bases, out of every other arm's
    # way; the draping robot waits beside the mold unless that is in a grasping arm's way.
    grasp_poses = []
    for name in ("grasp1", "grasp2"):
        per_stage = plans[name][0]
        Q = np.array([q for v in per_stage.values() for q in (v[0], v[2])] + [UPRIGHT])
        grasp_poses.append((arms[name].mold_spheres(Q).reshape(-1, 3),
                            np.tile(arms[name].spheres.spheres.radii, len(Q))))  # fmt: skip
    near = Obstacles(np.concatenate([c for c, _ in grasp_poses]),
                     np.concatenate([r for _, r in grasp_poses]))  # fmt: skip
    if da.clearance(q_wait[None], near)[0] < 0.0:
        q_wait = UPRIGHT.copy()
    T_wait = da.tcp_pose(q_wait, first.T_flange_tcp[0])
    timelines = {"drape": Timeline("drape", q_wait)}
    for name in ("grasp1", "grasp2"):
        timelines[name] = Timeline(name, UPRIGHT.copy())
    events: list[GripperEvent] = []

    def gripper(name: str, stage: int, command: str, seconds: float, action: str) -> None:
        tl = timelines[name]
        events.append(GripperEvent(name, stage, tl.end_s, command, seconds))
        tl.add(stage, dwell(tl.q_end, seconds, action, f"{command} the gripper"))

    held = {"grasp1": None, "grasp2": None}  # the stage whose location a robot holds
    regrasps: list[dict] = []  # how each regrasp was made
    lifts_skipped: list[int] = []  # strokes left without a lift along the normal

    def standing(names) -> Obstacles:
        """The named arms' spheres where their timelines end (they stand still there)."""
        c = [arms[n].mold_spheres(timelines[n].q_end)[0] for n in names]
        r = [arms[n].spheres.spheres.radii for n in names]
        owners = [n for n in names for _ in arms[n].spheres.spheres.radii]
        return Obstacles(np.concatenate(c), np.concatenate(r), owners)

    def grasp_way(name: str, also: tuple[str, ...] = ()) -> _Way:
        """A grasping robot moves while the draping robot (and ``also``) stand still."""
        return _Way(limits, top_m, standing(("drape", *also)))

    def short_leg(arm: _Arm, tl: Timeline, stage: int, q_to, way: _Way, action: str,
                  label: str) -> None:  # fmt: skip
        """A short move that must go straight (on or off the ply): checked, not routed."""
        ok, c = arm.line_clear(tl.q_end, q_to, way.obstacles)
        if not ok:
            raise InfeasibleError(
                f"{arm.name}: {label} (stage {stage}) comes {-c * 1e3:.1f} mm too close to "
                f"{arm.line_blocker(tl.q_end, q_to, way.obstacles)} (needs "
                f"{ARM_CLEARANCE_M * 1e3:.0f} mm from arms)"
            )
        tl.add(stage, leg(tl.q_end, q_to, limits, action, label))

    def let_go(name: str, stage: int, action: str, way: _Way) -> None:
        per_stage, _, T_tcp = plans[name]
        q_loc, T_loc, q_back, T_back = per_stage[held[name]]
        gripper(name, stage, "open", GRIPPER_OPEN_S, action)
        gripper(name, stage, "air_jet", AIR_JET_S, action)
        short_leg(arms[name], timelines[name], stage, q_back, way, action,
                  f"{name} backing out of the ply edge")  # fmt: skip
        held[name] = None

    def take(name: str, stage: int, action: str, way: _Way) -> None:
        per_stage, _, T_tcp = plans[name]
        q_loc, T_loc, q_back, T_back = per_stage[stage]
        tl = timelines[name]
        T_now = arms[name].tcp_pose(tl.q_end, T_tcp)
        _route(arms[name], tl, stage, q_back, T_now, T_back, T_tcp, way, action,
               f"{name} to grasp location of stage {stage}")  # fmt: skip
        short_leg(arms[name], tl, stage, q_loc, way, action, f"{name} moving in to the ply edge")
        gripper(name, stage, "close", GRIPPER_CLOSE_S, action)
        held[name] = stage

    def carry_to(name: str, stage: int, q_a: np.ndarray, way: _Way) -> None:
        """Carry the held ply from ``q_a`` to the stage's grasp location."""
        per_stage, _, T_tcp = plans[name]
        T_loc = per_stage[stage][1]
        # The same location on the held configuration's branch, so the carried ply is not
        # turned over by a change of branch (a wrist flip).
        q_b = per_stage[stage][0]
        try:
            q_near = arms[name].solve(T_loc, T_tcp, q_a, f"stage {stage}'s location")
            if np.abs(q_near - q_a).max() < np.abs(q_b - q_a).max():
                q_b = q_near
                q_back, T_back = _off(arms[name], T_loc, T_tcp, q_b, RETREAT_M,
                                      g_cone[name], "backing out")  # fmt: skip
                per_stage[stage] = (q_b, T_loc, q_back, T_back)
        except InfeasibleError:
            pass
        q_end = _carry(arms[name], timelines[name], stage, q_a, q_b, T_tcp, limits, way)
        if q_end is not q_b:  # the straight-line carry kept its own branch
            q_back, T_back = _off(arms[name], T_loc, T_tcp, q_end, RETREAT_M, g_cone[name],
                                  "backing out")  # fmt: skip
            per_stage[stage] = (q_end, T_loc, q_back, T_back)
        held[name] = stage

    def slide(name: str, stage: int, way: _Way) -> None:
        """Regrasp along the edge: open, slide the open fingers to the new point, close.

        The fingers keep the old location's attitude (the jaw along the edge) and follow the
        grasp plan's slide (``slide_m``), a straight leg wherever it runs within
        :data:`SLIDE_CHORD_M` of a line; then the new point is carried to its location.
        """
        per_stage, _, T_tcp = plans[name]
        q, T_old = per_stage[held[name]][0], per_stage[held[name]][1]
        gripper(name, stage, "open", GRIPPER_OPEN_S, "regrasp")
        gripper(name, stage, "air_jet", AIR_JET_S, "regrasp")
        path = slides[name][stage]
        for i in _chord_points(path, SLIDE_CHORD_M)[1:]:
            T = T_old.copy()
            T[:3, 3] = path[i]
            what = f"the regrasp slide of stage {stage} ({i} links along the edge)"
            try:
                q_next = arms[name].solve(T, T_tcp, q, what)
            except InfeasibleError:
                q_next = arms[name].solve(T, T_tcp, q, what, g_cone[name])
            q = _carry(arms[name], timelines[name], stage, q, q_next, T_tcp, limits, way,
                       "regrasp", f"{name} sliding along the ply edge", tcp_line=True)  # fmt: skip
        gripper(name, stage, "close", GRIPPER_CLOSE_S, "regrasp")
        carry_to(name, stage, q, way)

    def attempt(name: str, step) -> InfeasibleError | None:
        """Run ``step()``; if it is infeasible, undo what it added and return why."""
        per_stage, tl = plans[name][0], timelines[name]
        mark = (len(tl.pieces), len(events), held[name], dict(per_stage), len(regrasps))
        try:
            step()
        except InfeasibleError as exc:
            del tl.pieces[mark[0] :]
            del events[mark[1] :]
            held[name] = mark[2]
            per_stage.clear()
            per_stage.update(mark[3])
            del regrasps[mark[4] :]
            return exc
        return None

    def try_slide(name: str, stage: int, way: _Way) -> bool:
        """Slide the regrasp if the arm can; else undo what was added and say why."""
        exc = attempt(name, lambda: slide(name, stage, way))
        if exc is not None:
            log.warning("%s: stage %d's regrasp lets go of the ply instead of sliding: %s",
                        name, stage, exc)  # fmt: skip
            regrasps.append({"robot": name, "stage": stage, "how": "let go", "why": str(exc)})
            return False
        regrasps.append({"robot": name, "stage": stage, "how": "slide"})
        return True

    def reposition(name: str, stage: int, way: _Way) -> None:
        """Carry the held point to the stage's location; if the arm cannot, let go and retake."""
        q_held = plans[name][0][held[name]][0]
        exc = attempt(name, lambda: carry_to(name, stage, q_held, way))
        if exc is None:
            return
        log.warning("%s: stage %d's reposition lets go of the ply and takes it again: %s",
                    name, stage, exc)  # fmt: skip
        regrasps.append({"robot": name, "stage": stage, "how": "let go",
                         "why": f"the reposition cannot carry it: {exc}"})  # fmt: skip
        let_go(name, stage, "regrasp", way)
        take(name, stage, "regrasp", way)

    def stage_actions(name: str, stage: int, also: tuple[str, ...] = ()) -> None:
        """What the grasp plan has grasping robot ``name`` do at the start of ``stage``."""
        per_stage, actions, T_tcp = plans[name]
        way = grasp_way(name, also)
        act = actions.get(stage, "released")
        if act == "regrasp" and held[name] is not None and stage in slides[name]:
            if try_slide(name, stage, way):
                return
        if act in ("grasp", "regrasp") or (act == "reposition" and held[name] is None):
            if held[name] is not None:
                let_go(name, stage, "regrasp", way)
                if stage not in slides[name]:
                    regrasps.append({"robot": name, "stage": stage, "how": "let go",
                                     "why": "the grasp plan has no slide for it"})  # fmt: skip
            take(name, stage, "grasp" if act == "grasp" else "regrasp", way)
        elif act == "reposition":
            reposition(name, stage, way)
        elif act == "release" and held[name] is not None:
            let_go(name, stage, "release", way)
            tl = timelines[name]
            T_now = arms[name].tcp_pose(tl.q_end, T_tcp)
            T_home = arms[name].tcp_pose(tl.q_home, T_tcp)
            _route(arms[name], tl, stage, tl.q_home, T_now, T_home, T_tcp, way, "release",
                   f"{name} back to its start pose")  # fmt: skip

    for stage in range(1, n_stages + 1):
        t_stage = max(tl.end_s for tl in timelines.values())
        for tl in timelines.values():
            tl.wait_until(t_stage, stage, "wait" if tl.name == "drape" else "hold")
        # Both grasping robots act at once; if they would meet, grasp2 goes after grasp1.
        mark = (len(timelines["grasp2"].pieces), len(events), held["grasp2"],
                dict(plans["grasp2"][0]), len(regrasps))  # fmt: skip
        # grasp1 keeps clear of grasp2 where it stands (it may hold still all stage); only
        # if that finds no way does it plan as if grasp2 had moved off, which the pair check
        # below then decides.
        if attempt("grasp1", functools.partial(stage_actions, "grasp1", stage, ("grasp2",))):
            stage_actions("grasp1", stage)
        stage_actions("grasp2", stage)
        if _pair_gap(arms, timelines, t_stage) < ARM_CLEARANCE_M:
            tl2 = timelines["grasp2"]
            del tl2.pieces[mark[0] :]
            events[:] = [e for i, e in enumerate(events) if i < mark[1] or e.robot != "grasp2"]
            held["grasp2"] = mark[2]
            plans["grasp2"][0].clear()
            plans["grasp2"][0].update(mark[3])
            regrasps[:] = [r for i, r in enumerate(regrasps)
                           if i < mark[4] or r["robot"] != "grasp2"]  # fmt: skip
            tl2.wait_until(timelines["grasp1"].end_s, stage,
                           "hold" if held["grasp2"] is not None else "wait")  # fmt: skip
            stage_actions("grasp2", stage, also=("grasp1",))
            gap = _pair_gap(arms, timelines, t_stage)
            if gap < ARM_CLEARANCE_M:
                raise InfeasibleError(
                    f"stage {stage}: grasp1 and grasp2 come within {gap * 1e3:.1f} mm of each "
                    f"other (need {ARM_CLEARANCE_M * 1e3:.0f} mm) even one after the other: "
                    "grasp1's moves have no way round grasp2 where it stands"
                )
        t_ready = max(timelines[n].end_s for n in ("grasp1", "grasp2"))
        tl = timelines["drape"]
        tl.wait_until(t_ready, stage, "wait")
        drape_way = _Way(limits, top_m, standing(("grasp1", "grasp2")))
        T_tcp_now, from_surface = T_wait, False
        for k in sorted(k for k, p in enumerate(result.paths) if p.stage == stage):
            st = strokes[k]
            ds = st.stroke
            T0 = da.tcp_pose(ds.q[0], ds.T_flange_tcp[0])
            q_app, T_app = _off(da, T0, ds.T_flange_tcp[0], ds.q[0], LIFT_M, d.task.cone_rad,
                                f"the approach of stroke {k}")  # fmt: skip
            _route(da, tl, stage, q_app, T_tcp_now, T_app, ds.T_flange_tcp[0], drape_way,
                   "transit", f"drape to stroke {k}", on_surface=from_surface)  # fmt: skip
            from_surface = False
            short_leg(da, tl, stage, ds.q[0], drape_way, "transit", f"descent onto stroke {k}")
            tl.add(stage, Piece("roll", "stroke", st.duration_s, ds.q[0], ds.q[-1], st,
                                f"stroke {k}"))  # fmt: skip
            T1 = da.tcp_pose(ds.q[-1], ds.T_flange_tcp[-1])
            try:
                q_lift, T_lift = _off(da, T1, ds.T_flange_tcp[-1], ds.q[-1], LIFT_M,
                                      d.task.cone_rad, f"the lift after stroke {k}")  # fmt: skip
                short_leg(da, tl, stage, q_lift, drape_way, "transit", f"lift after stroke {k}")
            except InfeasibleError:
                # A stroke that ends with joints on their limits has no pose straight above
                # on its branch, and a straight lift may pass too near a grasping arm: the
                # next move then leaves the surface from the stroke's end, routed and checked
                # like every move.
                lifts_skipped.append(k)
                T_tcp_now, from_surface = T1, True
                continue
            T_tcp_now = T_lift
        _route(da, tl, stage, q_wait, T_tcp_now, T_wait, first.T_flange_tcp[0], drape_way,
               "transit", f"drape back to the wait pose after stage {stage}",
               on_surface=from_surface)  # fmt: skip
        t_done = tl.end_s
        for name in ("grasp1", "grasp2"):
            timelines[name].wait_until(t_done, stage, "hold" if held[name] is not None else "wait")
    # Whoever still holds the ply lets go once it is all rolled.
    for name in ("grasp1", "grasp2"):
        if held[name] is not None:
            per_stage, _, T_tcp = plans[name]
            timelines[name].wait_until(max(t.end_s for t in timelines.values()), n_stages,
                                       "hold")  # fmt: skip
            let_go(name, n_stages, "release", grasp_way(name, ("grasp1", "grasp2")))
            tl = timelines[name]
            T_now = arms[name].tcp_pose(tl.q_end, T_tcp)
            T_home = arms[name].tcp_pose(tl.q_home, T_tcp)
            _route(arms[name], tl, n_stages, tl.q_home, T_now, T_home, T_tcp,
                   grasp_way(name, tuple(n for n in ("grasp1", "grasp2") if n != name)),
                   "release", f"{name} back to its start pose")  # fmt: skip
    cycle = max(tl.end_s for tl in timelines.values())
    for tl in timelines.values():
        tl.wait_until(cycle, n_stages, "wait" if tl.name == "drape" else
                      ("hold" if held.get(tl.name) is not None else "wait"))  # fmt: skip
    return MotionPlan(
        timelines=timelines,
        events=sorted(events, key=lambda e: e.t_s),
        strokes=strokes,
        cycle_time_s=cycle,
        limits=limits,
        speed_cap_mps=speed_cap_mps,
        T_mold_robot={n: a.T_mold_robot for n, a in arms.items()},
        tools=tools,
        phase_s=time.perf_counter() - t_start,
        lifts_skipped=tuple(lifts_skipped),
        regrasps=tuple(sorted(regrasps, key=lambda r: (r["stage"], r["robot"]))),
    )


def _pair_gap(arms: dict, timelines: dict, t0_s: float) -> float:
    """Smallest clearance (m) of the two grasping arms from ``t0_s`` to their timelines' ends."""
    from plans.motion.knots import timeline_knots
    from plans.motion.verify import arm_arm_clearance

    names = ("grasp1", "grasp2")
    pieces = {n: [p for p in timelines[n].pieces if p[0] + p[2].duration_s > t0_s] for n in names}
    if any(not p for p in pieces.values()):
        return math.inf
    if all(all(p[2].kind == "dwell" for p in ps) for ps in pieces.values()):
        return math.inf  # neither moves
    knots = {n: timeline_knots(pieces[n]) for n in names}
    t1 = max(float(k[0][-1]) for k in knots.values())
    models = {n: (arms[n].spheres, arms[n].T_mold_robot) for n in names}
    return arm_arm_clearance(knots, models, t1, t0_s=t0_s)[0]


@dataclass(frozen=True)
class _StrokeJob:
    """What densifying and timing a stroke needs; inherited by forked workers."""

    placed: object
    arm: _Arm
    paths: tuple
    surface: object
    roller: object
    limits: MotionLimits
    speed_cap_mps: float

    def __call__(self, k: int) -> TimedStroke:
        ev, a = self.placed.evaluation, self.arm
        ds = densify_stroke(
            k, self.paths[k], ev.q[k], ev.T_flange_tcp[k], ev.variants[k], self.surface, a.ik,
            self.roller, self.speed_cap_mps, a.T_mold_robot, self.placed.task.cone_rad,
        )  # fmt: skip
        ds = refine_stroke(ds, a.ik, a.robot, self.roller, self.surface, self.limits,
                           a.T_mold_robot, self.placed.task.cone_rad)  # fmt: skip
        return time_stroke(ds, a.robot, self.limits, self.roller, self.speed_cap_mps,
                           self.surface, a.T_mold_robot)  # fmt: skip


_JOB: _StrokeJob | None = None


def _run_stroke(k: int):
    try:
        return _JOB(k)
    except InfeasibleError as exc:
        return exc


def _map_strokes(job: _StrokeJob, n: int, workers: int) -> list[TimedStroke]:
    """Every stroke densified and timed, on ``workers`` forked processes (in order).

    The workers inherit the job (IK, kernels, mold) from the fork; a stroke that cannot be
    timed comes back as its error and is raised here, the first in stroke order.
    """
    global _JOB
    import multiprocessing as mp

    if workers <= 1 or n < 8 or "fork" not in mp.get_all_start_methods():
        return [job(k) for k in range(n)]
    _JOB = job
    try:
        with mp.get_context("fork").Pool(min(workers, n)) as pool:
            out = pool.map(_run_stroke, range(n), chunksize=max(1, n // (4 * workers)))
    finally:
        _JOB = None
    for r in out:
        if isinstance(r, InfeasibleError):
            raise r
    return out


def _chord_points(path: np.ndarray, tol_m: float) -> list[int]:
    """Indices of ``path`` (n, 3) to keep so that each chord stays within ``tol_m`` of it."""
    keep, i = [0], 0
    while i < len(path) - 1:
        j = i + 1
        while j + 1 < len(path):
            a, b = path[i], path[j + 1]
            ab = b - a
            t = np.clip((path[i + 1 : j + 1] - a) @ ab / max(float(ab @ ab), 1e-18), 0.0, 1.0)
            off = np.linalg.norm(path[i + 1 : j + 1] - (a + t[:, None] * ab), axis=1)
            if off.max() > tol_m:
                break
            j += 1
        keep.append(j)
        i = j
    return keep


def _carry(arm: _Arm, tl: Timeline, stage, q_a, q_b, T_tcp, limits, way: _Way,
           action: str = "reposition", label: str = "",
           tcp_line: bool = False) -> np.ndarray:  # fmt: skip
    """Carry the held ply from one location to the next, the TCP at most CARRY_SPEED_MPS.

    Straight in joint space when that is clear (and not ``tcp_line``); otherwise the
    gripper moves along the straight line between the two TCP poses (orientation by slerp),
    in steps of at most :data:`CARRY_STEP_M` and :data:`CARRY_STEP_RAD`, each step's IK
    warm-started at the last and each leg checked. Every leg is stretched until its fastest
    sample is that slow. Returns the configuration it ends at (``q_b``, or the Cartesian
    path's own end on the branch it kept).
    """
    what = label or f"carrying the ply to its stage-{stage} location"
    points = [q_a, q_b]
    if tcp_line:
        points = _cartesian_carry(arm, q_a, q_b, T_tcp, way, f"{what} (stage {stage})")
    elif not (clear := arm.line_clear(q_a, q_b, way.obstacles))[0]:
        joint = f"{-clear[1] * 1e3:.1f} mm too close to {arm.line_blocker(q_a, q_b, way.obstacles)}"
        points = _cartesian_carry(arm, q_a, q_b, T_tcp, way, f"{what} (stage {stage})", joint)
    for a, b in zip(points[:-1], points[1:], strict=True):
        tl.add(stage, _slow_leg(arm, a, b, T_tcp, limits, action,
                                label or f"{arm.name} reposition for stage {stage}"))  # fmt: skip
    return points[-1]


def _cartesian_carry(arm: _Arm, q_a, q_b, T_tcp, way: _Way, what: str, joint: str = ""):
    """Configurations along the TCP's straight line from q_a's pose to q_b's, or raise.

    ``joint`` says why the joint-space line was refused, for the message.
    """
    because = f"; straight in joint space it comes {joint}" if joint else ""
    T_a, T_b = arm.tcp_pose(q_a, T_tcp), arm.tcp_pose(q_b, T_tcp)
    R_ab = Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).as_rotvec()
    n = max(1, math.ceil(max(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]) / CARRY_STEP_M,
                             np.linalg.norm(R_ab) / CARRY_STEP_RAD)))  # fmt: skip
    points, q = [q_a], q_a
    for i in range(1, n + 1):
        f = i / n
        T = np.eye(4)
        T[:3, :3] = T_a[:3, :3] @ Rotation.from_rotvec(f * R_ab).as_matrix()
        T[:3, 3] = (1.0 - f) * T_a[:3, 3] + f * T_b[:3, 3]
        try:
            q_next = arm.solve(T, T_tcp, q, f"{what}, step {i} of {n} along the straight line")
        except InfeasibleError as exc:
            raise InfeasibleError(f"{exc}{because}") from None
        ok, c = arm.line_clear(q, q_next, way.obstacles)
        if not ok:
            raise InfeasibleError(
                f"{arm.name}: {what} comes {-c * 1e3:.1f} mm too close to "
                f"{arm.line_blocker(q, q_next, way.obstacles)} along the gripper's straight "
                f"line (step {i} of {n}){because}"
            )
        points.append(q_next)
        q = q_next
    return points


def _slow_leg(arm: _Arm, q_a, q_b, T_tcp, limits, action: str, label: str) -> Piece:
    """A rest-to-rest leg stretched until the TCP moves at most :data:`CARRY_SPEED_MPS`."""
    p = leg(q_a, q_b, limits, action, label)
    for _ in range(4):
        if p.duration_s <= 0.0:
            break
        t = np.linspace(0.0, p.duration_s, 50)
        q, qd, _ = p.at(t)
        v = max(np.linalg.norm(arm.robot.jacobian(qi, T_tcp)[:3] @ vi) for qi, vi in
                zip(q, qd, strict=True))  # fmt: skip
        if v <= CARRY_SPEED_MPS:
            break
        p = leg(q_a, q_b, limits, action, p.label,
                min_duration_s=p.duration_s * v / CARRY_SPEED_MPS * 1.02)  # fmt: skip
    return p
