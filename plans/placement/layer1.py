"""Layer 1 of robot placement (Sec. 7.7.1): promising base poses from the capability map.

Random samples in the feasible set, scored over the tolerance cones (waypoint violations, overall
reachability, manipulability), refined by a local search. Approximate by design: it never
solves IK; layer 2 decides.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from plans.errors import LayupError
from plans.placement.exact import SHELL_MARGIN_M
from plans.placement.tasks import Task
from plans.placement.types import Placement
from plans.robot.capability import CapabilityMap

if TYPE_CHECKING:
    from plans.distance import DistanceField


@dataclass(frozen=True)
class FeasibleSet:
    """Where a base may stand: a ring around the mold footprint, optionally one sector of it.

    Attributes:
        footprint: mold footprint ``(x_min, x_max, y_min, y_max)`` (m).
        min_gap_m: smallest distance from the base centre to the footprint (base radius
            plus clearance) (m).
        max_gap_m: largest distance from the base centre to the footprint (reach) (m).
        sector: optional ``(direction_rad, half_width_rad)``: only bases whose bearing from
            the mold centre lies within the sector.
        z_range_m: base height range (m); (0, 0) keeps the base on the table top.
        keepout: bases already placed, ``(x, y)`` each (m); a new base keeps
            ``keepout_m`` from each.
        keepout_m: smallest distance between two base centres (m).
    """

    footprint: tuple[float, float, float, float]
    min_gap_m: float = 0.15
    max_gap_m: float = 0.75
    sector: tuple[float, float] | None = None
    z_range_m: tuple[float, float] = (0.0, 0.0)
    keepout: tuple[tuple[float, float], ...] = ()
    keepout_m: float = 0.4

    def __post_init__(self) -> None:
        x0, x1, y0, y1 = self.footprint
        if not (x0 < x1 and y0 < y1):
            raise LayupError("feasible set footprint must be (x_min, x_max, y_min, y_max)")
        if not 0.0 <= self.min_gap_m < self.max_gap_m:
            raise LayupError("feasible set needs 0 <= min_gap_m < max_gap_m")
        if self.z_range_m[0] > self.z_range_m[1]:
            raise LayupError("feasible set z_range_m must be (low, high)")

    def gap(self, xy: np.ndarray) -> np.ndarray:
        """Distance (n,) of points (n, 2) to the footprint rectangle (0 inside) (m)."""
        x0, x1, y0, y1 = self.footprint
        dx = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - xy[:, 1], xy[:, 1] - y1), 0.0)
        return np.hypot(dx, dy)

    def contains(self, v: np.ndarray) -> np.ndarray:
        """Whether placement vectors (n, 4) (x, y, yaw, z) lie in the set."""
        v = np.atleast_2d(v)
        g = self.gap(v[:, :2])
        ok = (g >= self.min_gap_m) & (g <= self.max_gap_m)
        ok &= (v[:, 3] >= self.z_range_m[0] - 1e-12) & (v[:, 3] <= self.z_range_m[1] + 1e-12)
        if self.sector is not None:
            c = self.center
            bearing = np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0])
            d = (bearing - self.sector[0] + np.pi) % (2.0 * np.pi) - np.pi
            ok &= np.abs(d) <= self.sector[1]
        for x, y in self.keepout:
            ok &= np.hypot(v[:, 0] - x, v[:, 1] - y) >= self.keepout_m
        return ok

    @property
    def center(self) -> np.ndarray:
        """Centre of the footprint (2,)."""
        x0, x1, y0, y1 = self.footprint
        return np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1)])

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` placement vectors (n, 4) drawn uniformly from the set (rejection sampling).

        Yaw is uniform: the base's joint 1 turns +-170 deg, so yaw matters mostly through the
        gap at the back, which the capability map knows.
        """
        x0, x1, y0, y1 = self.footprint
        r = self.max_gap_m
        out = np.empty((0, 4))
        for _ in range(200):
            m = max(4 * n, 64)
            v = np.column_stack(
                [
                    rng.uniform(x0 - r, x1 + r, m),
                    rng.uniform(y0 - r, y1 + r, m),
                    rng.uniform(-np.pi, np.pi, m),
                    rng.uniform(self.z_range_m[0], self.z_range_m[1], m),
                ]
            )
            out = np.concatenate([out, v[self.contains(v)]])
            if len(out) >= n:
                return out[:n]
        raise LayupError("the feasible set for robot bases is empty; widen the gap range")


@dataclass(frozen=True)
class Score:
    """Layer-1 score of one placement (Sec. 7.7.1).

    Attributes:
        violations: waypoints none of whose orientations the map accepts, with any TCP the
            tool offers (what layer 2 can still try) when the task lists them.
        reachability: share of all collision-free cone orientations the map accepts with the
            wrist centre at least ``SHELL_MARGIN_M`` inside the reachable shell.
        manipulability: mean manipulability of the voxels of the accepted orientations.
        assigned_violations: waypoints none of whose cone orientations about the assigned
            TCP the map accepts (layer 2's first attempt).
        arm_blocked: of the waypoints the map accepts, those where the upper arm or forearm
            runs into the mold at every accepted orientation and every elbow swivel
            (:func:`arm_clear`; scaled to all waypoints; 0 when not screened).
    """

    violations: int
    reachability: float
    manipulability: float
    assigned_violations: int = 0
    arm_blocked: int = 0

    def key(self) -> tuple[float, ...]:
        """Sort key, best first.

        Fewest waypoints out of reach or blocked by the arm, then fewest violations (any TCP,
        then assigned), most reachability, then most manipulability.
        """
        return (
            self.violations + self.arm_blocked,
            self.violations,
            self.assigned_violations,
            -round(self.reachability, 3),
            -self.manipulability,
        )


# The arm screen: elbow swivels tried per flange pose, points per upper arm and forearm, and
# how far into the mold a sphere may reach before the pose counts as blocked (the proxy's
# links are straight segments between shoulder, elbow and wrist centre; the real spheres sit
# on the link frames, a few millimetres off them).
_SWIVELS = 8
_ARM_SLACK_M = 0.01
_ARM_POINTS = (
    (0.0, 0.25, 0.5, 0.75, 1.0),  # shoulder -> elbow, link 2-3 radius
    (0.3, 0.6),  # elbow -> wrist centre, link 4-5 radius (the wrist end is screened already)
)
_ARM_RADII_M = (0.080, 0.075)
_ARM_WAYPOINTS = 64
_ARM_OPTIONS = 6


def arm_clear(
    cmap: CapabilityMap, field: DistanceField, T_mold_robot: np.ndarray, T_base_flange: np.ndarray
) -> np.ndarray:
    """Whether some elbow swivel keeps the upper arm and forearm off the mold, per pose (n,).

    The iiwa's shoulder and wrist centre are fixed by the base and the flange pose; the elbow
    lies on the circle of points ``upper_m`` from the shoulder and ``fore_m`` from the wrist,
    with the upper arm within joint 2's range of the base z axis. A pose passes if at one of
    ``_SWIVELS`` elbow positions on that circle the links' spheres reach at most
    ``_ARM_SLACK_M`` into the mold's distance field. A necessary test for layer 2's collision
    constraint up to that slack (joints 3 and 5 may forbid the swivel that passes), which on a
    tall mold (F) rejects bases beside it that reach its far side only through it.

    Args:
        cmap: the capability map (its :class:`ArmBounds` give the arm's geometry).
        field: the mold's distance field (mold frame).
        T_mold_robot: base pose of each query (n, 4, 4).
        T_base_flange: flange pose of each query in its base frame (n, 4, 4).
    """
    b = cmap.bounds
    n = len(T_base_flange)
    if b is None or field is None or n == 0:
        return np.ones(n, dtype=bool)
    S = np.asarray(b.shoulder, dtype=float)
    W = T_base_flange[:, :3, 3] - b.wrist_offset_m * T_base_flange[:, :3, 2]
    v = W - S
    d = np.linalg.norm(v, axis=1)
    u = v / np.maximum(d, 1e-9)[:, None]
    a, f = b.upper_m, b.fore_m
    dd = np.clip(d, abs(a - f) + 1e-9, a + f)
    x = (a * a - f * f + dd * dd) / (2.0 * dd)
    rho = np.sqrt(np.maximum(a * a - x * x, 0.0))
    # A basis of the plane normal to u.
    ref = np.where(np.abs(u[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(u, ref)
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    e2 = np.cross(u, e1)
    psi = np.linspace(0.0, 2.0 * np.pi, _SWIVELS, endpoint=False)
    C = S + u * x[:, None]
    E = C[:, None] + rho[:, None, None] * (
        np.cos(psi)[None, :, None] * e1[:, None] + np.sin(psi)[None, :, None] * e2[:, None]
    )  # (n, s, 3)
    upper = E - S
    cos_q2 = upper[..., 2] / a
    swing_ok = cos_q2 >= math.cos(b.q2_max_rad) - 1e-6  # (n, s)
    pts, rad = [], []
    for (fractions, r), (P0, P1) in zip(
        zip(_ARM_POINTS, _ARM_RADII_M, strict=True),
        ((np.broadcast_to(S, E.shape), E), (E, np.broadcast_to(W[:, None], E.shape))),
        strict=True,
    ):
        for t in fractions:
            pts.append(P0 + t * (P1 - P0))
            rad.append(r)
    P = np.stack(pts, axis=2)  # (n, s, k, 3) in the base frame
    R, p = T_mold_robot[:, :3, :3], T_mold_robot[:, :3, 3]
    P_w = np.einsum("nij,nskj->nski", R, P) + p[:, None, None]
    dist = np.asarray(field.distance(P_w.reshape(-1, 3)), dtype=float).reshape(P.shape[:3])
    clear = np.all(dist - np.array(rad) >= -_ARM_SLACK_M, axis=2) & swing_ok
    return clear.any(axis=1)


class Layer1:
    """Scores placements of one task with the capability map and refines them.

    Args:
        task: the robot's task.
        cmap: capability map of the flange.
        max_waypoints: waypoints used for scoring (an even stride over all of them; every
            path's first and last waypoint is always kept).
        max_options: cone orientations per waypoint used for scoring.
    """

    def __init__(
        self,
        task: Task,
        cmap: CapabilityMap,
        max_waypoints: int = 48,
        max_options: int = 6,
        max_any: int = 12,
        field=None,
    ) -> None:
        self.task = task
        self.cmap = cmap
        self.field = field
        N = task.n_waypoints
        stride = max(1, math.ceil(N / max(1, max_waypoints)))
        self.waypoints = np.arange(0, N, stride)
        opts = task.T_mold_flange_options[self.waypoints]
        valid = task.options_valid[self.waypoints]
        m = opts.shape[1]
        pick = np.unique(np.linspace(0, m - 1, min(max_options, m)).round().astype(int))
        self._options = opts[:, pick]  # (w, o, 4, 4)
        self._valid = valid[:, pick]
        self._n_assigned = self._options.shape[1]
        if task.T_mold_flange_any is not None and max_any > 0:
            a_opts = task.T_mold_flange_any[self.waypoints]
            a_valid = task.any_valid[self.waypoints]
            ma = a_opts.shape[1]
            pick = np.unique(np.linspace(0, ma - 1, min(max_any, ma)).round().astype(int))
            self._options = np.concatenate([self._options, a_opts[:, pick]], axis=1)
            self._valid = np.concatenate([self._valid, a_valid[:, pick]], axis=1)
        # A waypoint with no collision-free cone orientation fails wherever the robot stands;
        # it is the task's problem, not the placement's, and would only flatten the scores.
        self._has_option = self._valid.any(axis=1)
        self._options_flat = self._options.reshape(-1, 4, 4)
        self._n_waypoints = task.n_waypoints
        self._speed = task.speed_mps or 0.0
        self._force = task.force_n
        self._fine: Layer1 | None = None
        if max_waypoints < N or max_options < 12:
            # Built now, not on the first ranking: it would otherwise count in the time to
            # the first placement.
            self._fine = Layer1(
                task, cmap, max_waypoints=10**9, max_options=12, max_any=12, field=field
            )

    @property
    def fine(self) -> Layer1:
        """The same scorer over every waypoint and more cone orientations (for final ranks)."""
        if self._fine is None:
            self._fine = Layer1(
                self.task,
                self.cmap,
                max_waypoints=10**9,
                max_options=12,
                max_any=12,
                field=self.field,
            )
        return self._fine

    def score_vectors(self, V: np.ndarray, arm: bool = False) -> list[Score]:
        """Scores of placement vectors (n, 4), one batched map query.

        ``arm`` also screens the upper arm and forearm against the mold (:func:`arm_clear`,
        needs the field) over an even subset of the waypoints: a few milliseconds per
        placement, so it is kept for the final ranking of the locally searched samples.
        """
        V = np.atleast_2d(V)
        w, o = self._valid.shape
        n = len(V)
        T_rm = _robot_mold(V)  # (n, 4, 4)
        valid = np.broadcast_to(self._valid, (n, w, o))
        flat = valid.reshape(-1)
        # Only the collision-free options, as one batched product (einsum is slow here).
        opts = self._options_flat  # (w * o, 4, 4)
        keep = self._valid.reshape(-1)
        T = (T_rm[:, None] @ opts[None, keep]).reshape(-1, 4, 4)
        ok = np.zeros(n * w * o, dtype=bool)
        deep = np.zeros(n * w * o, dtype=bool)
        sigma = np.zeros(n * w * o)
        if len(T):
            cm = self.cmap
            acc = cm.accepts(T)  # False outside the map
            v0 = np.maximum(cm.grid.index(T[:, :3, 3]), 0)
            # The map bounds what any configuration in a voxel can do: a process needing more
            # cannot be served there (Sec. 7.7.1, last paragraph).
            acc &= (cm.speed_mps[v0] >= self._speed) & (cm.force_n[v0] >= self._force)
            ok[flat] = acc
            sigma[flat] = np.where(acc, cm.manipulability[v0], 0.0)
            # Overall reachability counts the orientations reached with the wrist centre
            # clear of the shell's edge, where joint 4 would sit at a limit.
            deep[flat] = acc & (cm.shell_margin(T) >= SHELL_MARGIN_M)
        ok = ok.reshape(n, w, o)
        deep = deep.reshape(n, w, o)
        sigma = sigma.reshape(n, w, o)
        a = self._n_assigned
        n_valid = max(int(self._valid[:, :a].sum()), 1)
        scale = self._n_waypoints / w  # violations count over the subset, scaled to all
        blocked = np.zeros(n)
        if arm and self.field is not None:
            blocked = self._arm_blocked(V, ok)
        out = []
        for k in range(n):
            acc_k = ok[k, :, :a]
            reached_assigned = acc_k.any(axis=1) | ~self._has_option
            reached = reached_assigned | ok[k, :, a:].any(axis=1)
            manip = float(sigma[k, :, :a][acc_k].mean()) if acc_k.any() else 0.0
            out.append(
                Score(
                    int(round((w - int(reached.sum())) * scale)),
                    float(deep[k, :, :a].sum()) / n_valid,
                    manip,
                    int(round((w - int(reached_assigned.sum())) * scale)),
                    int(round(blocked[k])),
                )
            )
        return out

    def _arm_blocked(self, V: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """Waypoints (scaled to all) whose every screened accepted option is arm-blocked, (n,)."""
        n, w, o = ok.shape
        stride = max(1, math.ceil(w / _ARM_WAYPOINTS))
        rows = np.arange(0, w, stride)
        sub = ok[:, rows]  # (n, r, o)
        # The first few accepted options of each waypoint, spread over the option list.
        rank = np.cumsum(sub, axis=2)
        pick = sub & (rank <= _ARM_OPTIONS)
        kk, rr, oo = np.nonzero(pick)
        if not len(kk):
            return np.zeros(n)
        T_wr = np.stack([Placement.from_vector(v).T_mold_robot for v in V])
        T_rm = _robot_mold(V)
        T_f = T_rm[kk] @ self._options[rows[rr], oo]
        clear = arm_clear(self.cmap, self.field, T_wr[kk], T_f)
        free = np.zeros(sub.shape[:2], dtype=bool)
        np.logical_or.at(free, (kk, rr), clear)
        reached = sub.any(axis=2)
        return (reached & ~free).sum(axis=1) * (self._n_waypoints / len(rows))

    def local_search(
        self,
        v: np.ndarray,
        feasible: FeasibleSet,
        score: Score,
        steps: tuple[float, float, float] = (0.04, 0.04, np.deg2rad(12.0)),
        iterations: int = 6,
    ) -> tuple[np.ndarray, Score]:
        """Greedy descent over neighbouring placements (Sec. 7.7.1's state-space search).

        Moves to the best better neighbour (+- each step in x, y, yaw, and z if the set has a
        height range); halves the steps when none is better; stops at a local optimum.
        """
        step = np.array([steps[0], steps[1], steps[2], 0.04])
        dims = [0, 1, 2] + ([3] if feasible.z_range_m[1] > feasible.z_range_m[0] else [])
        for _ in range(iterations):
            nb = []
            for d in dims:
                for s in (-1.0, 1.0):
                    u = v.copy()
                    u[d] += s * step[d]
                    nb.append(u)
            nb = np.array(nb)
            nb = nb[feasible.contains(nb)]
            if not len(nb):
                break
            scores = self.score_vectors(nb)
            best = min(range(len(nb)), key=lambda i: scores[i].key())
            if scores[best].key() < score.key():
                v, score = nb[best], scores[best]
            else:
                step = step * 0.5
        return v, score

    def promising(
        self,
        feasible: FeasibleSet,
        rng: np.random.Generator,
        n_samples: int = 96,
        n_keep: int = 4,
        avoid: list[np.ndarray] | None = None,
        timings: dict[str, float] | None = None,
        arm: bool = False,
    ) -> list[tuple[Placement, Score]]:
        """Draw samples, refine the best by local search, return the best few (best first).

        Args:
            feasible: the feasible set.
            rng: random source.
            n_samples: random samples drawn.
            n_keep: how many of the best go through local search and are returned.
            avoid: placement vectors already handed out; near duplicates are skipped.
            timings: if given, ``generate_s`` (random samples and their scores) and
                ``maximise_s`` (local search and final ranking) are added to it (s).
            arm: rank with the arm screen too (:func:`arm_clear`, needs the field), and
                refine up to ``3 * n_keep`` more samples while every refined one has
                waypoints out of reach or blocked. Off in the anytime loop: over the whole
                ring it never changed a sample there, and on a 1086-waypoint task it costs
                a tenth of the time to the first placement; the choice of sides uses it.
        """
        t0 = time.perf_counter()
        V = feasible.sample(rng, n_samples)
        scores = self.score_vectors(V)
        order = sorted(range(len(V)), key=lambda i: scores[i].key())
        t1 = time.perf_counter()
        if timings is not None:
            timings["generate_s"] = timings.get("generate_s", 0.0) + t1 - t0
        found: list[np.ndarray] = []
        taken = list(avoid or [])
        # Twice as many as asked go through the local search on the quick score; the full
        # score over every waypoint then ranks them and keeps the best.
        rest = list(order)
        while rest and len(found) < 2 * n_keep:
            i = rest.pop(0)
            v, _ = self.local_search(V[i].copy(), feasible, scores[i])
            if any(_near(v, u) for u in taken):
                continue
            taken.append(v)
            found.append(v)
        if not found:
            return []
        fine = self.fine.score_vectors(np.array(found), arm=arm)
        # Where the arm screen blocks every refined sample (a base beside a tall mold, which
        # the map alone rates highly), a few more of the random samples are refined.
        extra = 0
        while arm and rest and extra < 3 * n_keep and min(sc.key() for sc in fine)[0] > 0:
            i = rest.pop(0)
            extra += 1
            v, _ = self.local_search(V[i].copy(), feasible, scores[i])
            if any(_near(v, u) for u in taken):
                continue
            taken.append(v)
            found.append(v)
            fine.extend(self.fine.score_vectors(v[None], arm=arm))
        ranked = sorted(zip(found, fine, strict=True), key=lambda vs: vs[1].key())[:n_keep]
        if timings is not None:
            timings["maximise_s"] = timings.get("maximise_s", 0.0) + time.perf_counter() - t1
        return [(Placement.from_vector(v), s) for v, s in ranked]


def _robot_mold(V: np.ndarray) -> np.ndarray:
    """``Placement.T_robot_mold`` of placement vectors (n, 4), batched: (n, 4, 4)."""
    c, s = np.cos(V[:, 2]), np.sin(V[:, 2])
    T = np.zeros((len(V), 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, s, -s, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    x, y, z = V[:, 0], V[:, 1], V[:, 3]
    T[:, 0, 3] = -(c * x + s * y)
    T[:, 1, 3] = -(-s * x + c * y)
    T[:, 2, 3] = -z
    return T


def _near(a: np.ndarray, b: np.ndarray) -> bool:
    dyaw = abs((a[2] - b[2] + np.pi) % (2.0 * np.pi) - np.pi)
    return bool(np.hypot(a[0] - b[0], a[1] - b[1]) < 0.02 and dyaw < np.deg2rad(5.0))
