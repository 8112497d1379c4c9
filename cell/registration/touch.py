"""Touch registration: the draping robot's roller touches the mold, a rigid fit places it.

The camera puts the mold within millimetres; touching makes it exact (paper Sec. 4.2). The
roller is the probe. Where it rests on a surface, or on an edge parallel to its axle, with its
mid-width contact circle, its axle centre lies one roller radius from the mold's solid: the
contact model the emulator uses too (a sphere of the roller's radius at the axle's middle).
The fit therefore needs no contact point, only axle centres, and treats faces and edges alike:
it moves the mold until every touched axle centre is one radius from the solid.

Three parts, each usable on its own:

- :func:`candidate_probes` and :func:`choose_probes`: where to touch. The top skin and flange
  fix z, roll and pitch; the top edges of the side walls, touched from outside and above, fix
  x, y and yaw. Probes are chosen greedily for the largest determinant of the fit's
  information matrix (D-optimal), among those the arm reaches with a collision-free approach.
- :class:`ProbePlanner` and :func:`touch`: the motions, planned with the placement's own IK
  and sphere model against the mold's distance field at the camera's estimate, and run through
  the HAL: a free move to a pose above the probe, a slow straight approach under impedance
  that stops when the external force passes a threshold, and the way back.
- :func:`fit_touches`: the rigid fit (Gauss-Newton on the exact distance to the mold's mesh,
  with outlier rejection), which refuses when the touches leave the pose unconstrained.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from cell.hal.clock import Clock
from cell.hal.errors import MotionError
from cell.hal.robot import MotionStatus, Robot
from cell.hal.trajectory import ImpedanceCommand, JointTrajectory
from cell.registration.errors import RegistrationError
from plans.motion.limits import MotionLimits

log = logging.getLogger(__name__)

#: Angle above the horizontal at which a wall's top edge is touched (rad): the contact normal
#: of an edge touch. Steep enough that the roller's underside stays clear of the table beside
#: a 10 mm wall, shallow enough that the touch says as much about x or y as about z.
EDGE_ANGLE_RAD = math.radians(50.0)
#: Where a slow approach starts and how far past the expected contact it may go, m. The
#: camera's estimate is good to a few millimetres; a touch that meets nothing by then is
#: reported as missing rather than pushed on.
STANDOFF_M = 0.010
OVERTRAVEL_M = 0.008
#: Speed of the slow approach, m/s: at the contact threshold the roller has pressed about
#: ``speed * detection delay`` further into its impedance spring, a few micrometres. It
#: applies over the last ``SLOW_ZONE_M`` before the expected contact and past it (the camera's
#: error); before that the approach runs at ``FAST_SPEED_MPS``.
APPROACH_SPEED_MPS = 0.005
SLOW_ZONE_M = 0.005
FAST_SPEED_MPS = 0.03
#: External force that means contact, N; the impedance spring's stiffness while touching, N/m.
CONTACT_FORCE_N = 1.5
TOUCH_STIFFNESS_N_M = 1500.0
#: Height of the free moves between probes above the probe point, m; and of the hub the
#: tour starts from, above the highest candidate probe, m.
ABOVE_M = 0.05
HUB_ABOVE_M = 0.15
#: How often the force is read during an approach, s (the roller travels 25 um meanwhile),
#: and how long the roller settles on its contact before the joints are read, s.
POLL_S = 0.005
SETTLE_S = 0.2
#: Curvature below which a surface counts as flat for choosing touches, 1/m (a 0.5 m radius).
FLAT_CURVATURE_M_INV = 2.0
#: A candidate's roller may come this much closer to the mold elsewhere than at the probe
#: point, m (the check that the touch meets what it is meant to).
CONTACT_CHECK_M = 5e-5
#: Smallest eigenvalue of the touches' scaled information (:func:`information`, unit-variance
#: touches, rotations as motion at a mold-sized lever) the fit accepts, and the one the
#: choice of probes aims for (twice as much: one outlier dropped still leaves enough).
MIN_INFORMATION = 0.05
PLAN_INFORMATION = 2 * MIN_INFORMATION
#: Candidate spacing along edges and on the top, m; and the inset from corners and walls.
CANDIDATE_SPACING_M = 0.025
INSET_M = 0.03


@dataclass(frozen=True)
class Probe:
    """One place to touch, in the mold frame.

    Attributes:
        point_mold: Expected contact point on the mold (3,), m.
        normal_mold: Outward unit normal of the contact (3,): the approach comes along minus it.
        axle_mold: Unit direction of the roller's axle (3,), perpendicular to the normal.
        label: What it is, for messages ("edge -y at x=+0.100", "top at (+0.050, -0.020)").
        curvature_m_inv: Largest principal curvature of the surface there, 1/m (0 on a
            flat face or a straight edge).
    """

    point_mold: np.ndarray
    normal_mold: np.ndarray
    axle_mold: np.ndarray
    label: str
    curvature_m_inv: float = 0.0

    def axle_centre(self, radius_m: float, offset_m: float = 0.0) -> np.ndarray:
        """The axle centre (3,) when the roller is ``offset_m`` off the contact (mold frame)."""
        return self.point_mold + (radius_m + offset_m) * self.normal_mold


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def candidate_probes(mold, spacing_m: float = CANDIDATE_SPACING_M, radius_m: float | None = None,
                     surface: MoldSurface | None = None) -> list[Probe]:  # fmt: skip
    """Probes a roller can take on ``mold``: the side walls' top edges and the top surface.

    Edges are touched from outside and above at :data:`EDGE_ANGLE_RAD`, with the axle along
    the edge; top points (flange and skin) where the surface is flat or convex along the axle
    (a concave surface would meet a real roller at its ends, not at its mid-width circle).
    Given the roller's ``radius_m`` and the mold's exact ``surface``, a probe whose roller
    would meet the mold anywhere but at the probe point (a rising skin beside a flange point)
    is left out.
    """
    fp = mold.footprint
    out: list[Probe] = []
    c, s = math.cos(EDGE_ANGLE_RAD), math.sin(EDGE_ANGLE_RAD)
    edges = (
        ("-y", np.array([0.0, -1.0]), fp.v_min, (fp.u_min, fp.u_max), 0),
        ("+y", np.array([0.0, 1.0]), fp.v_max, (fp.u_min, fp.u_max), 0),
        ("-x", np.array([-1.0, 0.0]), fp.u_min, (fp.v_min, fp.v_max), 1),
        ("+x", np.array([1.0, 0.0]), fp.u_max, (fp.v_min, fp.v_max), 1),
    )
    for name, outward, at, (lo, hi), along in edges:
        n_pts = max(1, int((hi - lo - 2 * INSET_M) / spacing_m) + 1)
        ts = np.linspace(lo + INSET_M, hi - INSET_M, n_pts)
        for t in ts:
            xy = np.array([t, at]) if along == 0 else np.array([at, t])
            z = float(mold.height(xy[None])[0])
            normal = np.array([c * outward[0], c * outward[1], s])
            axle = np.array([1.0, 0.0, 0.0]) if along == 0 else np.array([0.0, 1.0, 0.0])
            where = f"{'x' if along == 0 else 'y'}={t:+.3f}"
            out.append(Probe(np.array([*xy, z]), normal, axle, f"edge {name} at {where}"))
    inset = min(INSET_M, max(0.5 * mold.flange_m, 0.005))
    gu = _grid(fp.u_min + inset, fp.u_max - inset, spacing_m)
    gv = _grid(fp.v_min + inset, fp.v_max - inset, spacing_m)
    xy = np.stack(np.meshgrid(gu, gv, indexing="ij"), -1).reshape(-1, 2)
    if len(xy):
        z = mold.height(xy)
        n = _unit(mold.normal(xy))
        H = _hessians(mold, xy)
        for p, zi, ni, Hi in zip(xy, z, n, H, strict=True):
            # The axle along whichever horizontal direction the surface bends less concavely.
            d = np.array([1.0, 0.0]) if Hi[0, 0] <= Hi[1, 1] else np.array([0.0, 1.0])
            if float(d @ Hi @ d) > 1.0 / 0.3:  # concave tighter than a 300 mm radius
                continue
            axle = _unit(np.array([d[0], d[1], 0.0]) - np.dot([d[0], d[1], 0.0], ni) * ni)
            kappa = float(np.abs(np.linalg.eigvalsh(Hi)).max())
            out.append(Probe(np.array([p[0], p[1], zi]), ni, axle,
                             f"top at ({p[0]:+.3f}, {p[1]:+.3f})", kappa))  # fmt: skip
    if radius_m is not None and surface is not None and out:
        A = np.array([q.axle_centre(radius_m) for q in out])
        gap = np.linalg.norm(A - surface.closest(A), axis=1)
        out = [q for q, g in zip(out, gap, strict=True) if g >= radius_m - CONTACT_CHECK_M]
    return out


def _grid(lo: float, hi: float, step: float) -> np.ndarray:
    """Points from ``lo`` to ``hi`` (both included) at most ``step`` apart."""
    if hi < lo:
        return np.zeros(0)
    return np.linspace(lo, hi, int(math.ceil((hi - lo) / step - 1e-9)) + 1)


def _hessians(mold, xy: np.ndarray, h: float = 2e-3) -> np.ndarray:
    """Second derivatives of the mold's top at ``xy`` (n, 2), by central differences (n, 2, 2)."""
    ex, ey = np.array([h, 0.0]), np.array([0.0, h])
    f = lambda q: mold.height(q)  # noqa: E731
    f0 = f(xy)
    fxx = (f(xy + ex) - 2 * f0 + f(xy - ex)) / h**2
    fyy = (f(xy + ey) - 2 * f0 + f(xy - ey)) / h**2
    fxy = (f(xy + ex + ey) - f(xy + ex - ey) - f(xy - ex + ey) + f(xy - ex - ey)) / (4 * h**2)
    return np.stack([np.stack([fxx, fxy], -1), np.stack([fxy, fyy], -1)], -2)


def weight(probe: Probe) -> float:
    """How much a touch there is worth, in (0, 1]: less where the surface curves.

    A curved surface's touch depends on what a flat one's does not: the roller's exact radius
    and cover, and the surface's own form error against its CAD (a machined skin's, or the
    emulator's 1 cm facets'); a flat face or a straight edge is a datum. Curvatures below
    :data:`FLAT_CURVATURE_M_INV` count as flat.
    """
    return 1.0 / math.sqrt(1.0 + (probe.curvature_m_inv / FLAT_CURVATURE_M_INV) ** 2)


def _rows(points: np.ndarray, normals: np.ndarray, centre: np.ndarray, scale_m: float):
    """Rows ``[n, (p - c) x n / L]`` of the linearised point-to-plane fit (k, 6)."""
    lever = np.cross(points - centre, normals) / scale_m
    return np.concatenate([normals, lever], axis=1)


def information(probes: Sequence[Probe], centre: np.ndarray, scale_m: float) -> np.ndarray:
    """The fit's information matrix (6, 6) for unit-variance touches at ``probes``.

    Rotations are scaled by ``scale_m`` (a lever of the mold's size), so that its eigenvalues
    compare a millimetre of translation with a millimetre of motion at the mold's edge.
    """
    P = np.array([p.point_mold for p in probes]).reshape(-1, 3)
    N = np.array([p.normal_mold for p in probes]).reshape(-1, 3)
    J = _rows(P, N, centre, scale_m) * np.array([weight(p) for p in probes])[:, None]
    return J.T @ J


def choose_probes(
    candidates: Sequence[Probe],
    usable: Callable[[Probe], bool],
    n: int = 8,
    centre: np.ndarray | None = None,
    scale_m: float = 0.15,
    min_gap_m: float = 0.04,
    n_max: int | None = None,
    min_information: float = 0.0,
) -> list[Probe]:
    """``n`` probes or more, greedily the one that most raises ``log det`` of the information.

    ``usable`` says whether the arm can take a probe (it is asked lazily, best first, so the
    expensive reach test runs on few candidates). Probes closer than ``min_gap_m`` to one
    already chosen are skipped: two touches side by side say little more than one. Past
    ``n``, probes are added (up to ``n_max``) while the information's smallest eigenvalue is
    below ``min_information``: where the arm cannot take the best probes for a direction,
    several lesser ones make up for them (the ``log det`` gain is largest along the weakest
    direction, so the greedy step aims at it).
    """
    n_max = n if n_max is None else max(n, n_max)
    centre = np.zeros(3) if centre is None else np.asarray(centre, float)
    P = np.array([p.point_mold for p in candidates])
    N = np.array([p.normal_mold for p in candidates])
    J = _rows(P, N, centre, scale_m) * np.array([weight(p) for p in candidates])[:, None]
    A = 1e-6 * np.eye(6)
    chosen: list[int] = []
    refused: set[int] = set()
    while len(chosen) < n or (
        len(chosen) < n_max and np.linalg.eigvalsh(A).min() < min_information
    ):
        # log det(A + j j^T) = log det A + log(1 + j^T A^-1 j): rank by the second term.
        Ainv = np.linalg.inv(A)
        gain = np.einsum("ki,ij,kj->k", J, Ainv, J)
        order = np.argsort(-gain, kind="stable")
        picked = None
        for k in order:
            k = int(k)
            if k in refused or k in chosen:
                continue
            if chosen and np.min(np.linalg.norm(P[chosen] - P[k], axis=1)) < min_gap_m:
                continue
            if usable(candidates[k]):
                picked = k
                break
            refused.add(k)
        if picked is None:
            break
        chosen.append(picked)
        A = A + np.outer(J[picked], J[picked])
    return [candidates[k] for k in chosen]


# --- the motions ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ProbeMotion:
    """The planned joint motions of one touch.

    Attributes:
        probe: The probe.
        q_above: Configuration :data:`ABOVE_M` above the approach start (7,).
        q_over: Configuration higher up over it, at the hub's height, with the same
            orientation (7,), or None: the way in and out goes through it.
        q_path: Configurations along the slow approach (m, 7), from :data:`STANDOFF_M` off the
            expected contact to :data:`OVERTRAVEL_M` past it.
        s_m: Distance along the approach of each row of ``q_path`` (m,), m, from 0.
        from_home: Planned from, and reached by way of, the start pose rather than the hub
            (the straight move from the hub is not clear, from home it is).
        via_base: Reach ``q_above`` by way of its base, the hub or home (no clear direct
            move from the previous probe).
        direct: Go from the previous probe's approach start straight to this one's (the
            joint-space line between them is clear), not up and over.
    """

    probe: Probe
    q_above: np.ndarray
    q_path: np.ndarray
    s_m: np.ndarray
    q_over: np.ndarray | None = None
    from_home: bool = False
    via_base: bool = False
    direct: bool = False


@dataclass(frozen=True)
class TouchTour:
    """The touches in the order they are taken, and the hub the tour starts and ends at.

    Attributes:
        q_home: Where the arm stands before and after (7,).
        q_hub: A pose high over the mold (7,), reached from home by a clear straight move,
            from which the probes are planned and reached (those whose way from it is not
            clear, from home; it is ``q_home`` where no such pose solves).
        motions: The touches.
    """

    q_home: np.ndarray
    q_hub: np.ndarray
    motions: tuple[ProbeMotion, ...]

    def __len__(self) -> int:
        return len(self.motions)


class ProbePlanner:
    """IK and clearance of the draping robot's probe motions, in the (estimated) mold frame.

    The placement's constrained IK (its sphere model, 3 mm clearance to the mold's distance
    field, manipulability bound), with the axle centre as the TCP and the roller free to turn
    about its axle within ``cone_rad``; the slow approach is solved every 2 mm.

    Args:
        mold: The mold.
        roller: The roller (``plans.robot.tools.Roller``).
        T_mold_robot: The robot's base in the mold frame, where the camera put the mold.
        limits: Joint limits of the free moves.
    """

    STEP_M = 0.002

    def __init__(self, mold, roller, T_mold_robot: np.ndarray, limits: MotionLimits,
                 cone_rad: float = math.radians(60.0)) -> None:  # fmt: skip
        from plans.placement.exact import IK_CLEARANCE_M, placement_spheres
        from plans.robot.ik import ConstrainedIk, IkSettings
        from plans.robot.model import Iiwa14

        self.mold, self.roller, self.limits = mold, roller, limits
        self.T_mold_robot = np.asarray(T_mold_robot, float)
        self.T_robot_mold = np.linalg.inv(self.T_mold_robot)
        self.field = mold.distance_field()
        self.robot = Iiwa14(payload=roller.payload)
        self.spheres = placement_spheres(self.robot, roller)
        sp = self.spheres.spheres
        self._true_radii = sp.radii + roller.contact_allowance_m * sp.contact
        settings = IkSettings(min_manipulability=0.01, clearance_m=IK_CLEARANCE_M, max_restarts=4)
        self.ik = ConstrainedIk(self.robot, settings, self.spheres, self.field, self.T_mold_robot)
        self.cone_rad = float(cone_rad)
        self.T_flange_axle = roller.T_flange_axle

    def _target(self, probe: Probe, offset_m: float):
        from plans.robot.ik import IkTarget

        z = -probe.normal_mold
        y = probe.axle_mold
        x = np.cross(y, z)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, y, z])
        T[:3, 3] = probe.axle_centre(self.roller.radius_m, offset_m)
        return IkTarget(self.T_robot_mold @ T, self.T_flange_axle, self.cone_rad)

    def _solve(self, probe: Probe, offset_m: float, q_guess: np.ndarray) -> np.ndarray | None:
        r = self.ik.solve(self._target(probe, offset_m), q_guess)
        return r.q if r.success else None

    def clearance(self, Q: np.ndarray, roller: bool = True) -> np.ndarray:
        """Smallest clearance (m) to the mold at rows of Q: arm and roller at its true size.

        Without ``roller``, the roller's working surface is left out (it touches on purpose).
        """
        T = self.T_mold_robot
        p = self.spheres.centers_batch(np.atleast_2d(Q)) @ T[:3, :3].T + T[:3, 3]
        d = np.asarray(self.field.distance(p.reshape(-1, 3)), float).reshape(p.shape[:2])
        c = d - self._true_radii
        if not roller:
            c = c[:, ~self.spheres.spheres.contact.astype(bool)]
        return c.min(axis=1)

    def line_clear(self, q0: np.ndarray, q1: np.ndarray, margin_m: float = 0.003) -> bool:
        """Whether the joint-space line q0-q1 keeps every sphere ``margin_m`` off the mold.

        Sampled so that no sphere moves more than 2 mm between samples (a sphere moves at most
        1.3 m per radian of any joint).
        """
        n = int(np.ceil(1.3 * np.abs(np.asarray(q1) - q0).sum() / 0.002)) + 1
        f = np.linspace(0.0, 1.0, max(n, 2))[:, None]
        return bool(self.clearance(q0 + f * (q1 - q0)).min() >= margin_m)

    def _line(self, q0: np.ndarray, n_base: np.ndarray, s: np.ndarray) -> np.ndarray | None:
        """Configurations (len(s), 7) moving the axle from q0's by ``-s n`` at q0's orientation.

        Least-norm Newton steps from each point to the next: the arm is redundant, and a full
        IK solve per point lets the elbow wander between them.
        """
        T0 = self.robot.fk(q0) @ self.T_flange_axle
        lim = self.robot.limits
        Q = [np.asarray(q0, float)]
        for si in s[1:]:
            p = T0[:3, 3] - si * n_base
            q = Q[-1].copy()
            for _ in range(4):
                T, J = self.robot.kinematics(q, self.T_flange_axle)
                R = T[:3, :3] @ T0[:3, :3].T
                w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
                err = np.concatenate([p - T[:3, 3], -w])
                q = q + np.linalg.lstsq(J, err, rcond=1e-6)[0]
                if np.abs(err).max() < 1e-7:
                    break
            if np.abs(err).max() > 1e-5 or not lim.contains(q):
                return None
            Q.append(q)
        return np.array(Q)

    def hub(self, p_mold: np.ndarray, q_home: np.ndarray) -> np.ndarray | None:
        """The tour's hub: the roller's underside at ``p_mold``, looking down; None if none.

        The pose must be reached from ``q_home`` by a straight move clear of the mold (axle
        along x or y, warm-started at home).
        """
        centre = np.asarray(p_mold, float)
        up = np.array([0.0, 0.0, 1.0])
        for axle in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
            q = self._solve(Probe(centre, up, axle, "hub"), 0.0, q_home)
            if q is not None and self.line_clear(q_home, q):
                return q
        return None

    def plan(self, probe: Probe, q_guess: np.ndarray) -> ProbeMotion | None:
        """The motions of one touch, or None where the arm cannot take it safely."""
        p_above = probe.point_mold + np.array([0.0, 0.0, ABOVE_M]) + STANDOFF_M * probe.normal_mold
        above = Probe(p_above, probe.normal_mold, probe.axle_mold, probe.label)
        q_above = self._solve(above, 0.0, q_guess)
        if q_above is None:
            return None
        s = np.arange(0.0, STANDOFF_M + OVERTRAVEL_M + 1e-9, self.STEP_M)
        q0 = self._solve(probe, STANDOFF_M, q_above)
        if q0 is None or not self.line_clear(q_above, q0):
            return None
        Q = self._line(q0, self.T_robot_mold[:3, :3] @ probe.normal_mold, s)
        if Q is None:
            return None
        # The first half of the approach keeps the whole tool clear (the distance field's
        # voxels blur an edge by a couple of millimetres); past it the roller is meant to
        # touch, and only the rest of the arm must stay off.
        free = s <= 0.5 * STANDOFF_M + 1e-9
        if self.clearance(Q[free]).min() < 0.0 or self.clearance(Q, roller=False).min() < 0.0:
            return None
        return ProbeMotion(probe, q_above, Q, s)

    def over(self, m: ProbeMotion, z_m: float) -> np.ndarray | None:
        """The pose over ``m``'s above pose at height ``z_m`` (mold frame); None if none.

        It has the same orientation, and a straight move down from it is clear: the way to a
        probe turns the roller into its attitude high over the mold, where no part of the
        tool can meet it, then goes straight down.
        """
        p = m.probe
        rise = z_m - (p.point_mold[2] + ABOVE_M + STANDOFF_M * p.normal_mold[2])
        if rise <= 0.0:
            return None
        p_over = p.point_mold + np.array([0.0, 0.0, ABOVE_M + rise]) + STANDOFF_M * p.normal_mold
        q = self._solve(Probe(p_over, p.normal_mold, p.axle_mold, p.label), 0.0, m.q_above)
        if q is None or not self.line_clear(q, m.q_above):
            return None
        return q


def plan_touches(
    planner: ProbePlanner, candidates: Sequence[Probe], q_home: np.ndarray, n: int = 8,
    scale_m: float = 0.15, n_max: int | None = None,
) -> TouchTour:  # fmt: skip
    """Choose ``n`` probes the arm can take and order them into one clear tour.

    Probes are planned from two bases: a hub high over the mold (:meth:`ProbePlanner.hub`)
    and the start pose. From where the arm stands (folded, upright, at a plan's home) the way
    to a probe on the mold's far side or top often runs through the mold, and an IK
    warm-started there lands in far-off configurations; from over the mold, looking down,
    both are short. A probe on the near side is often reached better from the start pose. A
    probe is usable when its motions solve (:meth:`ProbePlanner.plan`, warm-started at the
    base) and the straight moves from its base to the pose over it at the hub's height and
    down (:meth:`ProbePlanner.over`), or else straight to the pose above it, are clear; the
    hub is tried first. More probes (up to ``n_max``, default ``2 n``) are taken while the
    chosen ones would leave a direction less than :data:`PLAN_INFORMATION` constrained: the
    fit refuses below :data:`MIN_INFORMATION`, and the margin lets it drop an outlier and
    still answer.
    The tour goes to the nearest probe in joint space, and so on; a probe no clear move
    reaches from the last is reached by way of the bases.
    """
    q_home = np.asarray(q_home, float)
    # The hub: over the candidates' centre, HUB_ABOVE_M over the highest of them.
    P = np.array([p.point_mold for p in candidates]).reshape(-1, 3)
    lo, hi = P.min(axis=0), P.max(axis=0)
    hub_z = float(hi[2]) + HUB_ABOVE_M
    q_hub = planner.hub(np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hub_z]), q_home)
    if q_hub is None:
        log.info("no clear hub over the mold: probes are planned from the start pose")
        q_hub = q_home  # the one base (``from_home`` stays False: the same pose)
    planned: dict[int, ProbeMotion] = {}

    bases = [(q_hub, False)] + ([(q_home, True)] if q_hub is not q_home else [])

    def usable(p: Probe) -> bool:
        for base, from_home in bases:
            m = planner.plan(p, base)
            if m is None:
                continue
            q_over = planner.over(m, hub_z)
            if q_over is not None and planner.line_clear(base, q_over):
                planned[id(p)] = dataclasses.replace(m, q_over=q_over, from_home=from_home)
                return True
            if planner.line_clear(base, m.q_above):
                planned[id(p)] = dataclasses.replace(m, from_home=from_home)
                return True
        return False

    chosen = choose_probes(candidates, usable, n, scale_m=scale_m,
                           n_max=2 * n if n_max is None else n_max,
                           min_information=PLAN_INFORMATION)  # fmt: skip
    todo = [planned[id(p)] for p in chosen]
    tour: list[ProbeMotion] = []
    q = q_home
    while todo:
        todo.sort(key=lambda m: float(np.abs(m.q_above - q).sum()))
        for k, m in enumerate(todo):
            if tour and planner.line_clear(q, m.q_above):
                tour.append(todo.pop(k))
                q = m.q_above
                break
        else:  # the first, or nothing reachable from here directly: by way of the bases
            m = todo.pop(0)
            tour.append(dataclasses.replace(m, via_base=True))
            q = m.q_above
    # Between neighbours, the way along the mold (start to start) where it keeps clear: half
    # the moves of going up and over.
    for k in range(1, len(tour)):
        a, b = tour[k - 1], tour[k]
        if not b.via_base and planner.line_clear(a.q_path[0], b.q_path[0], margin_m=0.005):
            tour[k] = dataclasses.replace(b, direct=True)
    return TouchTour(q_home, q_hub, tuple(tour))


def _path_trajectory(
    q_path: np.ndarray,
    s_m: np.ndarray,
    speed_mps: Callable[[np.ndarray], np.ndarray],
    accel_mps2: float = 0.5,
    dt_s: float = 0.01,
) -> JointTrajectory:
    """Rest-to-rest along ``q(s)`` (a cubic spline in s) under a speed limit ``speed_mps(s)``.

    The fastest speed profile within the limit and ``accel_mps2``: a forward pass that
    accelerates, a backward pass that brakes in time, on a 0.1 mm grid.
    """
    from scipy.interpolate import CubicSpline

    spline = CubicSpline(s_m, q_path, axis=0)
    L = float(s_m[-1])
    grid = np.linspace(0.0, L, max(3, int(math.ceil(L / 1e-4)) + 1))
    ds = grid[1] - grid[0]
    # A node takes the lower limit of the two intervals it bounds: the speed then never
    # exceeds a limit anywhere inside an interval (the time integration is linear in v).
    v = np.asarray(speed_mps(grid), float).copy()
    v[:-1] = np.minimum(v[:-1], v[1:])
    v[0] = v[-1] = 0.0
    for i in range(1, len(v)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * accel_mps2 * ds))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * accel_mps2 * ds))
    t_grid = np.concatenate([[0.0], np.cumsum(2 * ds / np.maximum(v[1:] + v[:-1], 1e-12))])
    T = float(t_grid[-1])
    t = np.linspace(0.0, T, max(2, int(math.ceil(T / dt_s)) + 1))
    s = np.interp(t, t_grid, grid)
    sd = np.interp(t, t_grid, v)
    q = spline(s)
    qd = spline(s, 1) * sd[:, None]
    q[0], q[-1] = q_path[0], q_path[-1]
    qd[0] = qd[-1] = 0.0
    return JointTrajectory(t, q, qd)


def approach_speed(s_m: np.ndarray) -> np.ndarray:
    """The approach's speed limit along it (m/s): fast to the slow zone, slow through it."""
    return np.where(np.asarray(s_m) < STANDOFF_M - SLOW_ZONE_M, FAST_SPEED_MPS, APPROACH_SPEED_MPS)


@dataclass(frozen=True)
class Touch:
    """What one touch measured.

    Attributes:
        probe: Where it was meant to touch.
        axle_world: The axle centre at contact (3,), m, from the measured joints; None if the
            approach met nothing.
        force_n: External force when it stopped, N.
        travel_m: How far along the slow approach it went before the contact, m.
    """

    probe: Probe
    axle_world: np.ndarray | None
    force_n: float
    travel_m: float


def _run(robot: Robot, traj: JointTrajectory | None) -> None:
    if traj is None:
        return
    robot.start(traj)
    try:
        status = robot.wait()
    except MotionError as exc:  # blocked on the way: the arm met something it should not
        raise RegistrationError(f"{robot.name}: a probe motion failed ({exc}); check what "
                                "the arm met, then register again") from None  # fmt: skip
    if status is not MotionStatus.DONE:
        raise RegistrationError(f"{robot.name}: a probe motion ended {status.value}; check the "
                                "arm and run the registration again")  # fmt: skip


def _leg(q0: np.ndarray, q1: np.ndarray, limits: MotionLimits) -> JointTrajectory | None:
    from cell.execution.motions import join_leg

    return join_leg(q0, q1, limits)


def touch(
    robot: Robot,
    clock: Clock,
    tour: TouchTour,
    planner: ProbePlanner,
    T_world_robot: np.ndarray,
    limits: MotionLimits,
) -> list[Touch]:
    """Take every planned touch through the HAL and return what each measured.

    For each touch: a free move to the pose above it (or straight from the last approach
    start, where :attr:`ProbeMotion.direct`; by way of the bases, the hub or home, where
    :attr:`ProbeMotion.via_base`), down to the approach start, then under impedance
    (:data:`TOUCH_STIFFNESS_N_M`, no contact force) an approach, slow near the contact, that is
    stopped the moment the external force passes :data:`CONTACT_FORCE_N`; the joints then
    measured give the axle centre. Back to the approach start under impedance, then on in
    position control. Back by its base, the arm ends where it started.
    """
    q_home = np.array(robot.commanded_position())
    if np.max(np.abs(q_home - tour.q_home)) > 1e-6:
        raise RegistrationError(f"{robot.name} is not where its touches were planned from; "
                                "plan them again")  # fmt: skip
    out: list[Touch] = []
    q_here = q_home
    prev: ProbeMotion | None = None
    stiff = np.full(3, TOUCH_STIFFNESS_N_M)
    R_world_base = np.asarray(T_world_robot, float)[:3, :3]

    def base(m: ProbeMotion | None) -> np.ndarray:
        return tour.q_home if m is None or m.from_home else tour.q_hub

    def goto(q: np.ndarray) -> None:
        nonlocal q_here
        _run(robot, _leg(q_here, q, limits))
        q_here = q

    for m in tour.motions:
        if not m.direct:
            if prev is not None:
                goto(prev.q_above)
            if m.via_base:
                # Every move here was checked clear: a pose above a probe to its base (by
                # the pose over it, if it has one), and between the two bases.
                if prev is not None and prev.q_over is not None:
                    goto(prev.q_over)
                goto(base(prev))
                goto(base(m))
                if m.q_over is not None:
                    goto(m.q_over)
            goto(m.q_above)
        _run(robot, _leg(q_here, m.q_path[0], limits))
        robot.set_impedance(ImpedanceCommand(stiff, 0.0))
        robot.start(_path_trajectory(m.q_path, m.s_m, approach_speed))
        force, hit = 0.0, False
        while robot.motion_status().moving:
            force = float(np.linalg.norm(robot.external_wrench().force_n))
            if force >= CONTACT_FORCE_N:
                robot.stop()
                hit = True
                break
            clock.sleep(POLL_S)
        try:
            robot.wait()
        except MotionError as exc:
            raise RegistrationError(f"{robot.name}: the approach of {m.probe.label} failed "
                                    f"({exc}); check what the arm met, then register "
                                    "again") from None  # fmt: skip
        axle, travel = None, 0.0
        if hit:
            clock.sleep(SETTLE_S)
            q = np.asarray(robot.joint_state().positions_rad, float)
            axle = (T_world_robot @ planner.robot.fk(q) @ planner.T_flange_axle)[:3, 3].copy()
            start = (T_world_robot @ planner.robot.fk(m.q_path[0]) @ planner.T_flange_axle)[:3, 3]
            n_world = R_world_base @ planner.T_robot_mold[:3, :3] @ m.probe.normal_mold
            travel = float(np.dot(start - axle, n_world))
            force = float(np.linalg.norm(robot.external_wrench().force_n))
        log.info("touch %s: %s", m.probe.label,
                 f"contact at {force:.1f} N after {travel * 1e3:.1f} mm" if hit
                 else "nothing met")  # fmt: skip
        # Back off under impedance first: the spring's equilibrium lies past the contact,
        # and position control there would press the roller into the mold.
        _run(robot, _leg(np.array(robot.commanded_position()), m.q_path[0], limits))
        robot.set_impedance(None)
        q_here = np.array(robot.commanded_position())
        prev = m
        out.append(Touch(m.probe, axle, force, travel))
    if prev is not None:
        goto(prev.q_above)
        if prev.q_over is not None:
            goto(prev.q_over)
        goto(base(prev))
    goto(q_home)
    return out


# --- the fit ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TouchFit:
    """The rigid fit of the touches.

    Attributes:
        T_world_mold: The fitted mold pose (4, 4).
        residuals_m: Distance of each touched axle centre from the solid less the radius, at
            the fit, m (k,); NaN for a touch that met nothing.
        inliers: Which touches the fit kept (k,) bool.
        rmse_m: RMS residual of the inliers, m.
        min_eigenvalue: Smallest eigenvalue of the scaled information of the inliers: how
            well the weakest direction is constrained (touches' worth, unit normals).
        iterations: Gauss-Newton iterations of the last fit.
    """

    T_world_mold: np.ndarray
    residuals_m: np.ndarray
    inliers: np.ndarray
    rmse_m: float
    min_eigenvalue: float
    iterations: int
    labels: tuple[str, ...] = field(default=())


class MoldSurface:
    """Exact distance from points to the mold's solid (its triangle mesh), mold frame."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        import open3d as o3d

        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(np.asarray(vertices, np.float32))
        mesh.triangle.indices = o3d.core.Tensor(np.asarray(faces, np.int32))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(mesh)
        self._o3d = o3d

    def closest(self, p_mold: np.ndarray) -> np.ndarray:
        """Closest points on the solid's surface to ``p_mold`` (k, 3)."""
        q = self._o3d.core.Tensor(np.asarray(p_mold, np.float32))
        return self._scene.compute_closest_points(q)["points"].numpy().astype(float)


def _exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of ``[v, w]`` (6,) (first order in v is enough for small steps)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(xi[3:]).as_matrix()
    T[:3, 3] = xi[:3]
    return T


def _gaps(A_world: np.ndarray, T: np.ndarray, surface: MoldSurface):
    """Axle centres in the mold frame at ``T``, unit directions from the solid, distances."""
    Ti = np.linalg.inv(T)
    a = A_world @ Ti[:3, :3].T + Ti[:3, 3]
    d = a - surface.closest(a)
    dist = np.linalg.norm(d, axis=1)
    return a, d / np.maximum(dist, 1e-12)[:, None], dist


def _fit(A_world: np.ndarray, surface: MoldSurface, radius_m: float, T0: np.ndarray,
         centre: np.ndarray, scale_m: float, iterations: int = 30):  # fmt: skip
    """Gauss-Newton on ``|closest(T^-1 a) - T^-1 a| - r``; returns (T, residuals, J, iters)."""
    T = T0.copy()
    Tc = np.eye(4)
    Tc[:3, 3] = centre
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007 (the count is returned)
        a, u, dist = _gaps(A_world, T, surface)
        # T <- T exp(xi): the axle in the new mold frame moves by -(v + w x a); scaled w.
        J = -_rows(a, u, centre, scale_m)
        step, *_ = np.linalg.lstsq(J, -(dist - radius_m), rcond=None)
        xi = np.concatenate([step[:3], step[3:] / scale_m])
        # a point a moves by -(v + w x (a - centre)) about the centre: T exp about the centre.
        T = T @ Tc @ _exp(xi) @ np.linalg.inv(Tc)
        if np.abs(step).max() < 1e-8:
            break
    a, u, dist = _gaps(A_world, T, surface)
    return T, dist - radius_m, _rows(a, u, centre, scale_m), it


def _check_constrained(J: np.ndarray, min_eigenvalue: float) -> float:
    """The smallest eigenvalue of ``J^T J``; raise if it is below ``min_eigenvalue``."""
    eig = float(np.linalg.eigvalsh(J.T @ J).min())
    if eig < min_eigenvalue:
        raise RegistrationError(f"the touches leave the mold's pose unconstrained in one "
                                f"direction (information {eig:.3f} < {min_eigenvalue}); "
                                "touch more places, on walls and top")  # fmt: skip
    return eig


def fit_touches(
    touches: Sequence[Touch],
    surface: MoldSurface,
    radius_m: float,
    T_world_mold_initial: np.ndarray,
    centre_mold: np.ndarray | None = None,
    scale_m: float = 0.15,
    outlier_m: float = 0.5e-3,
    min_eigenvalue: float = MIN_INFORMATION,
    max_shift_m: float = 0.01,
) -> TouchFit:
    """The mold pose that puts every touched axle centre one roller radius from its solid.

    Gauss-Newton from the camera's estimate, on the exact distance to the mold's mesh. While
    a kept touch is more than ``outlier_m`` off and more than seven are kept, the touch without
    which the others agree best is dropped (a touch on dirt, on the table, a false contact).

    Raises:
        RegistrationError: fewer than six touches met the mold, the kept touches leave a
            direction unconstrained (smallest scaled eigenvalue below ``min_eigenvalue``), or
            the fit moved more than ``max_shift_m`` from the camera's estimate.
    """
    labels = tuple(t.probe.label for t in touches)
    met = np.array([t.axle_world is not None for t in touches])
    if met.sum() < 6:
        raise RegistrationError(f"only {int(met.sum())} of {len(touches)} touches met the mold "
                                "(6 are needed); check the mold is on the table where the "
                                "camera saw it and register again")  # fmt: skip
    A = np.array([t.axle_world for t in touches if t.axle_world is not None], float)
    idx = np.flatnonzero(met)
    centre = np.zeros(3) if centre_mold is None else np.asarray(centre_mold, float)
    keep = np.ones(len(A), bool)
    T0 = np.asarray(T_world_mold_initial, float)

    def residuals(T: np.ndarray) -> np.ndarray:
        return _gaps(A, T, surface)[2] - radius_m

    T, _, J, iters = _fit(A, surface, radius_m, T0, centre, scale_m)
    # Dropping touches only loses information: touches that leave a direction free now
    # leave it free whatever is dropped.
    _check_constrained(J, min_eigenvalue)
    all_res = residuals(T)
    # One bad touch pulls a least-squares fit towards it and spreads its error over the
    # others, so the worst residual need not be the bad touch: drop the touch without which
    # the rest agree best (one fit per candidate: touches are few).
    while np.abs(all_res[keep]).max() > outlier_m and keep.sum() > 7:
        best = None
        for k in np.flatnonzero(keep):
            trial = keep.copy()
            trial[k] = False
            Tk, _, Jk, it_k = _fit(A[trial], surface, radius_m, T0, centre, scale_m)
            rk = residuals(Tk)
            score = float(np.abs(rk[trial]).max())
            if best is None or score < best[0]:
                best = (score, k, Tk, Jk, it_k, rk)
        _, k, T, J, iters, all_res = best
        keep[k] = False
    kept = np.abs(all_res[keep])
    eig = _check_constrained(J, min_eigenvalue)
    full = np.full(len(touches), np.nan)
    full[idx] = all_res
    inl = np.zeros(len(touches), bool)
    inl[idx[keep]] = True
    rmse = float(np.sqrt(np.mean(all_res[keep] ** 2)))
    fit = TouchFit(T, full, inl, rmse, eig, iters, labels)
    shift = float(np.linalg.norm(T[:3, 3] - T0[:3, 3]))
    if shift > max_shift_m:
        raise RegistrationError(f"the touches put the mold {shift * 1e3:.1f} mm from where the "
                                "camera saw it; check the camera's calibration and the mold, "
                                "then register again")  # fmt: skip
    if kept.max() > 2 * outlier_m:
        raise RegistrationError(f"the touches do not agree with the mold's shape (worst "
                                f"{kept.max() * 1e3:.2f} mm off); check the mold is the "
                                "planned one and clean, then register again")  # fmt: skip
    return fit
