"""Drape strokes as timed joint motions: densified constrained IK, then TOPP-RA.

The placement solved each stroke at its waypoints (10 mm apart by default). Here every gap
wider than ``max_spacing_m`` gets waypoints of its own on the mold surface, solved by the same
constrained IK warm-started from its neighbours, and the joint path through all of them is
time-parameterised by TOPP-RA under joint speed and acceleration limits and a TCP speed cap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint
import toppra.interpolator
from toppra.constraint import DiscretizationType

from plans.errors import InfeasibleError, LayupError
from plans.motion.limits import MotionLimits
from plans.robot.ik import ConstrainedIk, IkTarget, path_twists
from plans.robot.model import Iiwa14
from plans.robot.se3 import rot_z
from plans.robot.tools import Roller
from plans.surface import Surface

#: Largest distance between the waypoints a stroke's joint path is solved at (m). The roller
#: then rolls at most 2.5 mm between the TOPP-RA grid points (midpoints added), where the
#: joint-space spline's departure from the surface is a few micrometres (tested).
MAX_SPACING_M = 0.005
#: Waypoints closer than this along the stroke are merged: TOPP-RA's spline fails on
#: near-duplicates.
MIN_SPACING_M = 2e-4
#: Shares of the limits the TOPP-RA problem is posed with; the rest absorbs what collocation
#: at grid points does not see between them and the cubic interpolation of the knots.
SPEED_SHARE = 0.97
ACCELERATION_SHARE = 0.85
TCP_SPEED_SHARE = 0.97


@dataclass(frozen=True)
class DenseStroke:
    """One stroke's waypoints after densification, with their solved configurations.

    Attributes:
        index: the stroke's index among the drape paths.
        stage: the drape stage it conforms.
        s_m: arc length of every waypoint along the stroke (n,), m, strictly increasing.
        T_mold_waypoint: waypoint frames (n, 4, 4) in the mold frame (the frames rolled, the
            roller's half-turn variant applied).
        T_flange_tcp: the TCP used at each waypoint (n, 4, 4).
        q: configurations (n, 7), rad.
        original: (n,) bool, True at the placement's waypoints, False at added ones.
    """

    index: int
    stage: int
    s_m: np.ndarray
    T_mold_waypoint: np.ndarray
    T_flange_tcp: np.ndarray
    q: np.ndarray
    original: np.ndarray


def _tcp_angle(T_flange_tcp: np.ndarray) -> np.ndarray:
    """Angle of contact-circle TCPs about the axle (rad), from their z axes (..., 4, 4)."""
    z = T_flange_tcp[..., :3, 2]
    return np.arctan2(z[..., 0], z[..., 2])


def _surface_frames(
    surface: Surface, p_mold: np.ndarray, x_hint: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Surface points nearest ``p_mold`` (n, 3) and roller frames there (n, 3, 3).

    z is the surface normal into the mold, x the hint made tangent, y = z x x: the frame
    convention of :func:`plans.toolpaths.frames_along`.
    """
    ps = surface.project_surface(surface.to_surface(p_mold))
    n_s = surface.normal_surface(ps[:, 0], ps[:, 1])
    pos = surface.to_mold(ps)
    z = -surface.to_mold(n_s)
    x = x_hint - np.einsum("ij,ij->i", x_hint, z)[:, None] * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return pos, np.stack([x, y, z], axis=2)


def densify_stroke(
    index: int,
    path,
    q: np.ndarray,
    T_flange_tcp: np.ndarray,
    variant: int,
    surface: Surface,
    ik: ConstrainedIk,
    roller: Roller,
    speed_mps: float,
    T_mold_robot: np.ndarray,
    cone_rad: float,
    max_spacing_m: float = MAX_SPACING_M,
) -> DenseStroke:
    """Add waypoints on the surface wherever the stroke's waypoints are farther apart.

    Args:
        index: the stroke's index (for messages).
        path: the drape path (``DrapePath``: positions (n, 3), rotations (n, 3, 3), stage).
        q: the placement's configurations at its waypoints (n, 7).
        T_flange_tcp: the TCP the placement used at each waypoint (n, 4, 4).
        variant: the placement's frame variant (1 and 3: the roller turned half a turn).
        surface: the mold's drapable surface.
        ik: the placement's constrained IK for this robot and base.
        roller: the roller (TCPs between two waypoints turn between theirs).
        speed_mps: the roller speed the velocity constraints are checked at.
        T_mold_robot: the robot base in the mold frame (4, 4).
        cone_rad: the roller's tolerance cone the placement solved with (rad).
        max_spacing_m: largest gap left between waypoints (m).

    Raises:
        InfeasibleError: an added waypoint fails a constraint; names stroke, where and which.
    """
    P, R = np.asarray(path.positions, float), np.asarray(path.rotations, float)
    Q = np.asarray(q, float)
    if np.isnan(Q).any():
        raise LayupError(f"stroke {index}: the placement left waypoints unsolved")
    if variant in (1, 3):
        R = R @ rot_z(np.pi)[:3, :3]
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    splits = np.maximum(1, np.ceil(seg / max_spacing_m - 1e-9).astype(int))
    theta = _tcp_angle(T_flange_tcp)
    T_robot_mold = np.linalg.inv(T_mold_robot)
    out_T, out_tcp, out_q, out_orig = [], [], [], []

    def frame(p, Rm):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rm, p
        return T

    out_T.append(frame(P[0], R[0]))
    out_tcp.append(T_flange_tcp[0])
    out_q.append(Q[0])
    out_orig.append(True)
    for i, k in enumerate(splits):
        if k > 1:
            f = np.arange(1, k) / k
            p_lin = (1 - f)[:, None] * P[i] + f[:, None] * P[i + 1]
            x_lin = (1 - f)[:, None] * R[i][:, 0] + f[:, None] * R[i + 1][:, 0]
            pos, rot = _surface_frames(surface, p_lin, x_lin)
            th = (1 - f) * theta[i] + f * theta[i + 1]
            targets = [
                IkTarget(T_robot_mold @ frame(pp, rr), roller.tcp(float(t)), cone_rad)
                for pp, rr, t in zip(pos, rot, th, strict=True)
            ]
            prev = Q[i]
            chain = [IkTarget(T_robot_mold @ out_T[-1], out_tcp[-1], cone_rad), *targets]
            twists, dts = path_twists(chain, speed_mps)
            for j, t in enumerate(targets):
                guess = (1 - f[j]) * Q[i] + f[j] * Q[i + 1]
                dt = dts[j + 1] if dts[j + 1] > 0 else None
                r = ik.solve(t, guess, q_prev=prev, twist=twists[j + 1], transition_time_s=dt)
                if not r.success:
                    v = r.violations[0]
                    raise InfeasibleError(
                        f"stroke {index} (stage {path.stage}): the waypoint added "
                        f"{f[j] * seg[i] * 1e3:.1f} mm after waypoint {i} fails the "
                        f"{v.constraint.value} constraint ({v.detail})"
                    )
                out_T.append(frame(pos[j], rot[j]))
                out_tcp.append(t.T_flange_tcp)
                out_q.append(r.q)
                out_orig.append(False)
                prev = r.q
        out_T.append(frame(P[i + 1], R[i + 1]))
        out_tcp.append(T_flange_tcp[i + 1])
        out_q.append(Q[i + 1])
        out_orig.append(True)
    T_all = np.array(out_T)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(T_all[:, :3, 3], axis=0), axis=1))])
    keep = np.zeros(len(s), dtype=bool)
    keep[0] = True
    last = 0
    for j in range(1, len(s)):
        if s[j] - s[last] >= MIN_SPACING_M:
            keep[j], last = True, j
    if not keep[-1]:  # the end is kept, the waypoint it nearly coincides with is not
        keep[last] = last == 0
        keep[-1] = True
    if s[-1] < MIN_SPACING_M:
        raise InfeasibleError(
            f"stroke {index} (stage {path.stage}) is {s[-1] * 1e3:.2f} mm long: too short to roll"
        )
    return DenseStroke(
        index=index,
        stage=int(path.stage),
        s_m=s[keep],
        T_mold_waypoint=T_all[keep],
        T_flange_tcp=np.array(out_tcp)[keep],
        q=np.array(out_q)[keep],
        original=np.array(out_orig)[keep],
    )


class _TcpSpeed(toppra.constraint.LinearConstraint):
    """A cap on the path speed: ``sd <= v_max / |dp/ds|``, as a bound on ``x = sd**2``.

    ``dp/ds`` is the fastest of the points the cap applies to (contact point and axle centre)
    per unit of path parameter, given at the grid points.
    """

    def __init__(self, gridpoints: np.ndarray, dp_ds: np.ndarray, v_max: float) -> None:
        super().__init__()
        self._grid = np.asarray(gridpoints, float)
        self._x_max = (v_max / np.maximum(np.asarray(dp_ds, float), 1e-9)) ** 2
        self.dof = 7

    def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
        if len(gridpoints) != len(self._grid) or not np.allclose(gridpoints, self._grid):
            raise LayupError("the TCP speed constraint was built for another grid")
        xbound = np.column_stack([np.zeros(len(gridpoints)), self._x_max])
        return None, None, None, None, None, None, xbound


class _PchipPath(toppra.interpolator.AbstractGeometricPath):
    """The joint path through a stroke's waypoints as a shape-preserving cubic (PCHIP).

    Between two waypoints no joint leaves the interval their values span, so a path whose
    waypoints lie within the joint range stays in it (a C2 spline overshoots where a joint
    rests against a limit). The path is C1; its second derivative jumps at waypoints, which
    the re-timing loop of :func:`time_stroke` absorbs.
    """

    def __init__(self, s: np.ndarray, Q: np.ndarray) -> None:
        from scipy.interpolate import PchipInterpolator

        self._s = np.asarray(s, float)
        self._Q = np.asarray(Q, float)
        self._p = PchipInterpolator(self._s, self._Q, axis=0)
        self._d = [self._p, self._p.derivative(1), self._p.derivative(2)]

    def __call__(self, path_positions, order: int = 0) -> np.ndarray:
        return self._d[order](path_positions)

    @property
    def dof(self) -> int:
        return self._Q.shape[1]

    @property
    def path_interval(self) -> np.ndarray:
        return np.array([self._s[0], self._s[-1]])

    @property
    def waypoints(self):
        return self._s, self._Q


class ConstAccelTrajectory:
    """A path timed by TOPP-RA: constant path acceleration between grid points, vectorised.

    The parametrisation toppra's ``ParametrizeConstAccel`` describes (``s`` quadratic in time
    on each grid interval), evaluated for whole arrays of times at once.

    Args:
        path: the joint path ``q(s)`` (``path(s, order)``).
        grid: grid points (N + 1,).
        sd: path speed at the grid points (N + 1,), >= 0.
    """

    def __init__(self, path, grid: np.ndarray, sd: np.ndarray) -> None:
        self.path = path
        self.grid = np.asarray(grid, float)
        self.sd = np.maximum(np.asarray(sd, float), 0.0)
        ds = np.diff(self.grid)
        self.sdd = 0.5 * np.diff(self.sd**2) / ds
        dt = 2.0 * ds / (self.sd[:-1] + self.sd[1:])
        self.times = np.concatenate([[0.0], np.cumsum(dt)])

    @property
    def duration(self) -> float:
        """Time from start to end (s)."""
        return float(self.times[-1])

    def state(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Path position, speed and acceleration ``(s, sd, sdd)`` at times ``t`` (m,)."""
        t = np.clip(np.asarray(t, float), 0.0, self.duration)
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.sdd) - 1)
        dt = t - self.times[i]
        u = self.sdd[i]
        s = np.minimum(self.grid[i] + self.sd[i] * dt + 0.5 * u * dt * dt, self.grid[i + 1])
        return s, self.sd[i] + u * dt, u

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint ``(q, qd, qdd)`` at times ``t`` (m,), each (m, 7)."""
        s, sd, sdd = self.state(t)
        d1 = self.path(s, 1)
        return (
            self.path(s),
            d1 * sd[:, None],
            self.path(s, 2) * (sd * sd)[:, None] + d1 * sdd[:, None],
        )


@dataclass(frozen=True)
class TimedStroke:
    """A stroke's time-optimal motion under the limits, from rest to rest.

    Attributes:
        stroke: the densified stroke.
        duration_s: its duration (s).
        trajectory: the timing along the path (:class:`ConstAccelTrajectory`).
        grid_s: the TOPP-RA grid (m).
        shares: the shares of the speed and acceleration limits it was finally timed with.
    """

    stroke: DenseStroke
    duration_s: float
    trajectory: object
    grid_s: np.ndarray
    shares: tuple[float, float, float]

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, qd, qdd)`` at times ``t`` (m,) from the stroke's start, each (m, 7)."""
        return self.trajectory(t)

    def knot_times(self) -> np.ndarray:
        """Times at which the path acceleration changes (the grid points' times)."""
        return self.trajectory.times


#: Re-timings of a stroke whose samples exceed a limit, each with the shares scaled down.
RETIMES = 4
#: A timed stroke is kept when no 1 ms sample exceeds this share of a limit; a re-timing aims
#: at ``RETIME_AIM``.
ACCEPT_RATIO = 0.99
RETIME_AIM = 0.975
#: Sample period of the check after each timing (s); ``layup verify`` checks every 1 ms.
CHECK_DT_S = 2e-3


def _foot_points(surface: Surface, centres_mold: np.ndarray) -> np.ndarray:
    """The contact points: feet of the axle centres on the surface (mold frame)."""
    return surface.to_mold(surface.project_surface(surface.to_surface(centres_mold)))


def _joint_path(s: np.ndarray, Q: np.ndarray, limits: MotionLimits):
    """The joint path through the waypoints: a C2 cubic spline, unless it leaves the range.

    A spline overshoots between waypoints where a joint rests against its limit; there the
    shape-preserving cubic (:class:`_PchipPath`) is taken, which never leaves the interval
    its waypoints span, at the price of a second derivative that jumps at the waypoints.
    """
    spline = toppra.SplineInterpolator(s, Q, bc_type="clamped")
    dense = np.linspace(s[0], s[-1], 8 * len(s))
    q = spline(dense)
    if np.all(q >= limits.q_min) and np.all(q <= limits.q_max):
        return spline
    return _PchipPath(s, Q)


def _rates(path, grid, robot, T_axle, T_mold_robot, surface) -> np.ndarray:
    """Per grid interval, how fast axle centre and contact point move per unit of arc length."""
    centre = (T_mold_robot @ robot.fk_batch(path(grid), T_axle))[:, :3, 3]
    foot = _foot_points(surface, centre)
    return np.maximum(np.linalg.norm(np.diff(centre, axis=0), axis=1),
                      np.linalg.norm(np.diff(foot, axis=0), axis=1)) / np.diff(grid)  # fmt: skip


def time_stroke(
    stroke: DenseStroke,
    robot: Iiwa14,
    limits: MotionLimits,
    roller: Roller,
    speed_cap_mps: float,
    surface: Surface,
    T_mold_robot: np.ndarray,
) -> TimedStroke:
    """Time-parameterise a densified stroke by TOPP-RA, from rest to rest.

    The path is the joint-space cubic through the waypoints over their arc length
    (:func:`_joint_path`); the grid holds every waypoint and the midpoint between each pair
    (twice as many grid points as waypoints, which toppra needs to be reliable). Joint speed
    and acceleration are bounded at shares of the limits, and the speed of the roller at a
    share of the cap: the fastest of the waypoint, the axle centre and the contact point (the
    axle centre's foot on the surface), which differ where the roller tilts in its cone or
    the surface curves. The timed stroke is then sampled every millisecond. Collocation
    sees the grid points only, so where a sample exceeds a limit the stroke is timed again:
    the roller's rate per unit of arc length on each grid interval raised to what the samples
    measured, the intervals over the acceleration limit halved, and the shares of the limits
    a sample exceeded scaled down.

    Raises:
        InfeasibleError: toppra cannot parameterise the stroke, or its samples still exceed
            a limit after :data:`RETIMES` re-timings (named, with what failed).
    """
    s, Q = stroke.s_m, stroke.q
    if len(s) < 2:
        raise InfeasibleError(f"stroke {stroke.index}: fewer than two waypoints to roll")
    path = _joint_path(s, Q, limits)
    grid = np.sort(np.concatenate([s, 0.5 * (s[1:] + s[:-1])]))
    T_axle = roller.T_flange_axle
    rate = _rates(path, grid, robot, T_axle, T_mold_robot, surface)
    shares = [SPEED_SHARE, ACCELERATION_SHARE, TCP_SPEED_SHARE]
    what = ""
    for _ in range(RETIMES + 1):
        # At each grid point the larger rate of its two intervals (the waypoint's is 1).
        dp_ds = np.maximum(1.0, np.maximum(np.r_[rate, rate[-1]], np.r_[rate[0], rate]))
        cons = [
            toppra.constraint.JointVelocityConstraint(limits.qd_max * shares[0]),
            toppra.constraint.JointAccelerationConstraint(
                limits.qdd_max * shares[1],
                discretization_scheme=DiscretizationType.Interpolation,
            ),
            _TcpSpeed(grid, dp_ds, speed_cap_mps * shares[2]),
        ]
        algo = toppra.algorithm.TOPPRA(
            cons, path, gridpoints=grid, parametrizer="ParametrizeConstAccel"
        )
        algo.compute_parameterization(0.0, 0.0)
        data = algo.problem_data
        if data.return_code != toppra.algorithm.ParameterizationReturnCode.Ok:
            raise InfeasibleError(
                f"stroke {stroke.index} (stage {stroke.stage}): TOPP-RA cannot time-"
                f"parameterise it under the joint limits and a {speed_cap_mps * 1e3:.0f} mm/s "
                f"roller speed ({data.return_code})"
            )
        traj = ConstAccelTrajectory(path, data.gridpoints, data.sd_vec)
        duration = traj.duration
        if not np.isfinite(duration) or duration <= 0.0:
            raise InfeasibleError(
                f"stroke {stroke.index}: TOPP-RA returned a duration of {duration}"
            )
        t = np.arange(0.0, duration + 0.5 * CHECK_DT_S, CHECK_DT_S)
        t[-1] = min(t[-1], duration)
        q, qd, qdd = traj(t)
        s_t, _, _ = traj.state(t)
        c = (T_mold_robot @ robot.fk_batch(q, T_axle))[:, :3, 3]
        f = _foot_points(surface, c)
        step = np.maximum(np.linalg.norm(np.diff(c, axis=0), axis=1),
                          np.linalg.norm(np.diff(f, axis=0), axis=1))  # fmt: skip
        v = step / np.diff(t)
        acc = (np.abs(qdd) / limits.qdd_max).max(axis=1)
        ratios = (
            float((np.abs(qd) / limits.qd_max).max()),
            float(acc.max()),
            float(v.max() / speed_cap_mps) if len(v) else 0.0,
        )
        if max(ratios) <= ACCEPT_RATIO:
            return TimedStroke(stroke, duration, traj, grid, tuple(shares))
        names = ("joint speed", "joint acceleration", "roller speed")
        what = ", ".join(f"{n} {r:.3f} of its limit" for n, r in zip(names, ratios, strict=True)
                         if r > ACCEPT_RATIO)  # fmt: skip
        # The rate each sample interval measured, raised into the grid interval it lies in.
        ds_t = np.diff(s_t)
        moving = ds_t > 1e-9
        k = np.clip(np.searchsorted(grid, 0.5 * (s_t[1:] + s_t[:-1]), side="right") - 1,
                    0, len(rate) - 1)  # fmt: skip
        np.maximum.at(rate, k[moving], step[moving] / ds_t[moving])
        if ratios[1] > ACCEPT_RATIO:
            over = np.unique(np.clip(np.searchsorted(grid, s_t[acc > ACCEPT_RATIO], "right") - 1,
                                     0, len(grid) - 2))  # fmt: skip
            mids = 0.5 * (grid[over] + grid[over + 1])
            old_grid, old_rate = grid, rate
            grid = np.sort(np.concatenate([grid, mids]))
            centre_of = 0.5 * (grid[1:] + grid[:-1])
            inherited = old_rate[np.clip(np.searchsorted(old_grid, centre_of, "right") - 1,
                                         0, len(old_rate) - 1)]  # fmt: skip
            rate = np.maximum(_rates(path, grid, robot, T_axle, T_mold_robot, surface), inherited)
        # Aim a little below the acceptance so that the next timing lands inside it.
        shares = [sh * min(1.0, RETIME_AIM / r) for sh, r in zip(shares, ratios, strict=True)]
    raise InfeasibleError(
        f"stroke {stroke.index} (stage {stroke.stage}): still over a limit after {RETIMES} "
        f"re-timings with smaller shares: {what}"
    )


#: Largest departure (m) of the roller from the surface allowed between two waypoints of the
#: joint path (axle centre off one radius, or any point of the axle closer than a radius);
#: where it is larger a waypoint is added between them.
REFINE_TOL_M = 3e-4
#: Rounds of halving, and the closest two waypoints may come by it (m).
REFINE_ROUNDS = 5
REFINE_MIN_M = 4e-4


def roller_departure(
    Q: np.ndarray, robot: Iiwa14, roller: Roller, T_mold_robot: np.ndarray, surface: Surface
) -> np.ndarray:
    """How far the roller is from resting on the surface (m) at each row of Q (n, 7).

    The larger of the axle centre's distance from one radius off the surface and the depth
    of any of nine points along the axle inside a radius of it.
    """
    from plans.motion.verify import AXLE_POINTS, _signed_distance

    T = T_mold_robot @ robot.fk_batch(np.atleast_2d(Q), roller.T_flange_axle)
    c, axis = T[:, :3, 3], T[:, :3, 1]
    off = np.linspace(-0.5 * roller.width_m, 0.5 * roller.width_m, AXLE_POINTS)
    pts = c[:, None, :] + off[None, :, None] * axis[:, None, :]
    d = _signed_distance(surface, pts.reshape(-1, 3)).reshape(len(c), -1)
    r = roller.radius_m
    return np.maximum(np.abs(_signed_distance(surface, c) - r), (r - d).max(axis=1))


def refine_stroke(
    stroke: DenseStroke,
    ik: ConstrainedIk,
    robot: Iiwa14,
    roller: Roller,
    surface: Surface,
    limits: MotionLimits,
    T_mold_robot: np.ndarray,
    cone_rad: float,
) -> DenseStroke:
    """Add waypoints where the joint path leaves the surface between two of them.

    Near a wrist or elbow singularity the joints turn fast for little roller motion, and a
    cubic between configurations 5 mm apart can lift the roller or press it in by
    millimetres. Each interval where the roller departs from the surface by
    :data:`REFINE_TOL_M` more than at its ends gets its midpoint on the surface, solved by the
    IK from the path's own configuration there, until it is within tolerance or the
    waypoints are :data:`REFINE_MIN_M` apart. A round that makes the worst departure larger
    (the IK settling on another elbow position in the middle) is not kept.
    """
    T_robot_mold = np.linalg.inv(T_mold_robot)
    best_dev, previous = np.inf, stroke
    for _ in range(REFINE_ROUNDS):
        s, Q = stroke.s_m, stroke.q
        path = _joint_path(s, Q, limits)
        probe = 0.5 * (s[:-1] + s[1:])
        dev = roller_departure(path(probe), robot, roller, T_mold_robot, surface)
        if dev.max() >= best_dev:
            return previous
        best_dev, previous = float(dev.max()), stroke
        ends = roller_departure(Q, robot, roller, T_mold_robot, surface)
        base = np.maximum(ends[:-1], ends[1:])
        bad = np.flatnonzero((dev > base + REFINE_TOL_M) & (np.diff(s) > REFINE_MIN_M))
        if not len(bad):
            return stroke
        Ta, Tb = stroke.T_mold_waypoint[bad], stroke.T_mold_waypoint[bad + 1]
        pos, rot = _surface_frames(surface, 0.5 * (Ta[:, :3, 3] + Tb[:, :3, 3]),
                                   0.5 * (Ta[:, :3, 0] + Tb[:, :3, 0]))  # fmt: skip
        theta = 0.5 * (_tcp_angle(stroke.T_flange_tcp[bad]) + _tcp_angle(
            stroke.T_flange_tcp[bad + 1]))  # fmt: skip
        q_mid = path(0.5 * (s[bad] + s[bad + 1]))
        new_T, new_tcp, new_q = [], [], []
        for j, i in enumerate(bad):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = rot[j], pos[j]
            tcp = roller.tcp(float(theta[j]))
            r = ik.solve(IkTarget(T_robot_mold @ T, tcp, cone_rad), q_mid[j], q_prev=Q[i])
            if not r.success:
                v = r.violations[0]
                raise InfeasibleError(
                    f"stroke {stroke.index} (stage {stroke.stage}): the waypoint added "
                    f"between waypoints {i} and {i + 1} to keep the roller on the surface "
                    f"fails the {v.constraint.value} constraint ({v.detail})"
                )
            new_T.append(T)
            new_tcp.append(tcp)
            new_q.append(r.q)
        order = np.argsort(np.concatenate([np.arange(len(s)), bad + 0.5]), kind="stable")
        T_all = np.concatenate([stroke.T_mold_waypoint, np.array(new_T)])[order]
        s_all = np.concatenate(
            [[0.0], np.cumsum(np.linalg.norm(np.diff(T_all[:, :3, 3], axis=0), axis=1))]
        )
        stroke = DenseStroke(
            index=stroke.index,
            stage=stroke.stage,
            s_m=s_all,
            T_mold_waypoint=T_all,
            T_flange_tcp=np.concatenate([stroke.T_flange_tcp, np.array(new_tcp)])[order],
            q=np.concatenate([Q, np.array(new_q)])[order],
            original=np.concatenate([stroke.original, np.zeros(len(bad), bool)])[order],
        )
    path = _joint_path(stroke.s_m, stroke.q, limits)
    probe = 0.5 * (stroke.s_m[1:] + stroke.s_m[:-1])
    last = roller_departure(path(probe), robot, roller, T_mold_robot, surface).max()
    return stroke if last < best_dev else previous
