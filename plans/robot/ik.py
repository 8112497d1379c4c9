"""Constrained inverse kinematics for the iiwa (paper Sec. 7.7.2, Eqs. 7-10, Table 7).

Damped least squares (Levenberg-Marquardt) with analytic derivatives: the pose task first, the
process constraints as one-sided penalties in its null space, joint limits as hard bounds.
A returned configuration always lies within the joint limits; a failure names the constraint.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv as _dposv

from plans.distance import DistanceField as VoxelField
from plans.errors import LayupError
from plans.robot import _ik_kernel as _kern
from plans.robot.model import (
    N_JOINTS,
    Iiwa14,
    cross3,
    jacobian_derivatives,
    manipulability_gradient,
    manipulability_single,
)
from plans.robot.se3 import angle_between, log3_batch, rot_y, skew
from plans.robot.spheres import DistanceField, SphereModel


class Constraint(enum.Enum):
    """The constraints of Sec. 7.7.2, in the order a failure report checks them."""

    JOINT_LIMITS = "joint_limits"
    POSITION = "position"
    ORIENTATION = "orientation"
    TOLERANCE_CONE = "tolerance_cone"
    SINGULARITY = "singularity"
    CONTINUITY = "continuity"
    TRANSITION = "transition_velocity"
    VELOCITY = "velocity"
    FORCE = "force"
    COLLISION = "collision"


_POSE = frozenset({Constraint.POSITION, Constraint.ORIENTATION, Constraint.TOLERANCE_CONE})
_VEL_FORCE = frozenset({Constraint.VELOCITY, Constraint.TRANSITION, Constraint.FORCE})


class ConstraintSequence(enum.Enum):
    """How constraints are applied (paper Table 7)."""

    ALL_AT_ONCE = 1  # sequence 1: p, v, f and c together
    ALL_BUT_COLLISION = 2  # sequence 2: p, v, f; collision only checked
    SUCCESSIVE = 3  # sequence 3: p (+ singularity, continuity), then + v f, then + c if needed


def _stages(sequence: ConstraintSequence) -> list[frozenset[Constraint]]:
    p = _POSE | {Constraint.SINGULARITY, Constraint.CONTINUITY}
    if sequence is ConstraintSequence.ALL_AT_ONCE:
        return [p | _VEL_FORCE | {Constraint.COLLISION}]
    if sequence is ConstraintSequence.ALL_BUT_COLLISION:
        return [p | _VEL_FORCE]
    return [p, p | _VEL_FORCE, p | _VEL_FORCE | {Constraint.COLLISION}]


_EYE3 = np.eye(3)

# The iiwa's three discrete self-motions that keep the flange pose: at the shoulder, elbow and
# wrist, R_z(a) R_y(b) R_z(c) = R_z(a + pi) R_y(-b) R_z(c + pi) for the joint triple
# (first, middle, last) of each. Joint spheres lie on the link axes, so a flipped
# configuration also has the same clearances; only joint values change.
_FLIPS = ((0, 1, 2), (2, 3, 4), (4, 5, 6))
# A joint closer than this to a limit counts as jammed there (rad).
_JAMMED_RAD = 1e-3


def equivalent_configurations(
    q: np.ndarray, q_min: np.ndarray, q_max: np.ndarray
) -> list[np.ndarray]:
    """Other configurations (7,) with the same flange pose as ``q``, within the limits.

    Compositions of the shoulder, elbow and wrist flips (each turns the outer joints of a
    triple by half a turn and mirrors the middle one), wrapped to (-pi, pi]; the identity is
    left out. A joint that a local solver drove into its limit (joints 1, 3, 5, 7 turn 340-350
    deg of a full turn) leaves it in one of these.
    """
    q = np.asarray(q, dtype=float).reshape(N_JOINTS)
    out: list[np.ndarray] = []
    for mask in range(1, 8):
        x = q.copy()
        for bit, (a, b, c) in enumerate(_FLIPS):
            if mask >> bit & 1:
                x[a] += np.pi
                x[b] = -x[b]
                x[c] += np.pi
        x = (x + np.pi) % (2.0 * np.pi) - np.pi
        # Exactly -pi or +pi, the representation within the limits (there are none at pi).
        if np.all(x >= q_min) and np.all(x <= q_max):
            out.append(x)
    return out


def jammed_joints(q: np.ndarray, q_min: np.ndarray, q_max: np.ndarray) -> np.ndarray:
    """Per joint (7,): -1 at the lower limit, +1 at the upper, 0 free (within 1 mrad)."""
    q = np.asarray(q, dtype=float).reshape(N_JOINTS)
    return np.where(q <= q_min + _JAMMED_RAD, -1, np.where(q >= q_max - _JAMMED_RAD, 1, 0))


def unjamming_flips(
    q_jam: np.ndarray, q_start: np.ndarray, q_min: np.ndarray, q_max: np.ndarray
) -> list[np.ndarray]:
    """Flips of ``q_start`` that give every joint jammed in ``q_jam`` room in its direction.

    ``q_jam`` is where a solve ended with joints on a limit (the same joints may have been
    moving there since ``q_start``, e.g. along a stroke). Returned best first: most room left
    for the jammed joints, measured from ``q_start``. Empty when no joint that a flip turns
    is jammed.
    """
    side = jammed_joints(q_jam, q_min, q_max)
    turned = np.array([1, 0, 1, 0, 1, 0, 1], dtype=bool)
    jam = (side != 0) & turned
    if not jam.any():
        return []
    ranked = []
    for x in equivalent_configurations(q_start, q_min, q_max):
        room = np.where(side > 0, q_max - x, x - q_min)[jam]
        before = np.where(side > 0, q_max - q_start, q_start - q_min)[jam]
        if np.all(room > before + 0.5):
            ranked.append((float(room.min()), x))
    ranked.sort(key=lambda r: -r[0])
    return [x for _, x in ranked]


def _rigid(name: str, T: np.ndarray) -> np.ndarray:
    T = np.array(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise LayupError(f"{name} must be a finite 4x4 transform")
    R = T[:3, :3]
    # det(R) = x . (y x z) in plain floats: np.linalg.det costs more than the whole check.
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if np.abs(R.T @ R - _EYE3).max() > 1e-6 or det < 0.0:
        raise LayupError(f"{name} must be a rigid transform (orthonormal, right-handed)")
    T.setflags(write=False)
    return T


@dataclass(frozen=True)
class IkTarget:
    """One waypoint for the TCP, in the robot base frame.

    Attributes:
        T_base_target: waypoint pose (4, 4).
        T_flange_tcp: the TCP used for this waypoint (4, 4), e.g. from the TCP assignment.
        cone_rad: None for a full 6-D pose; otherwise the roller's 1-axis tolerance (Eq. 8):
            the TCP y axis must equal the waypoint's y axis and the TCP z axis may deviate from
            the waypoint's z axis by at most ``cone_rad``.
        aim_tilt_rad: where in the cone the solver aims first: the waypoint frame turned by
            this about its y axis (e.g. the tilt a TCP assignment chose); |tilt| <= cone_rad.
            It changes the start of the search only, never the constraint.
    """

    T_base_target: np.ndarray
    T_flange_tcp: np.ndarray = field(default_factory=lambda: np.eye(4))
    cone_rad: float | None = None
    aim_tilt_rad: float = 0.0

    _M_target_base: pin.SE3 = field(init=False, repr=False, compare=False)

    @property
    def T_base_aim(self) -> np.ndarray:
        """The waypoint frame turned by ``aim_tilt_rad`` (4, 4): where the search aims first."""
        return self._centre.T_base_target if self.aim_tilt_rad != 0.0 else self.T_base_target

    @property
    def _centre(self) -> IkTarget:
        """The same waypoint without tolerance: the TCP frame on the waypoint frame."""
        c = self.__dict__.get("_centre_target")
        if c is None and self.aim_tilt_rad != 0.0:
            T = self.T_base_target.copy()
            T[:3, :3] = T[:3, :3] @ rot_y(self.aim_tilt_rad)
            c = IkTarget(T, self.T_flange_tcp, None)
            object.__setattr__(self, "_centre_target", c)  # derived data, not state
        if c is None:
            # The same, already checked frames: skip the checks of a fresh target.
            c = object.__new__(IkTarget)
            object.__setattr__(c, "T_base_target", self.T_base_target)
            object.__setattr__(c, "T_flange_tcp", self.T_flange_tcp)
            object.__setattr__(c, "cone_rad", None)
            object.__setattr__(c, "aim_tilt_rad", 0.0)
            object.__setattr__(c, "_M_target_base", self._M_target_base)
            object.__setattr__(self, "_centre_target", c)  # derived data, not state
        return c

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_base_target", _rigid("T_base_target", self.T_base_target))
        object.__setattr__(self, "T_flange_tcp", _rigid("T_flange_tcp", self.T_flange_tcp))
        T = self.T_base_target
        object.__setattr__(self, "_M_target_base", pin.SE3(T[:3, :3], T[:3, 3]).inverse())
        if self.cone_rad is not None and not 0.0 <= self.cone_rad < np.pi / 2:
            raise LayupError(f"cone_rad must lie in [0, pi/2), got {self.cone_rad}")
        tilt = float(self.aim_tilt_rad)
        object.__setattr__(self, "aim_tilt_rad", tilt)
        if tilt != 0.0 and (self.cone_rad is None or not abs(tilt) <= self.cone_rad + 1e-12):
            raise LayupError(f"aim_tilt_rad {tilt} needs a cone of at least that much")


@dataclass(frozen=True)
class IkSettings:
    """Tolerances, process requirements and limits applied by the solver.

    Attributes:
        position_tol_m: allowed TCP position error (m).
        orientation_tol_rad: allowed error of the aligned axis (1-axis) or of the whole
            rotation (6-D pose) (rad).
        min_manipulability: delta of the singularity constraint, sigma >= delta.
        min_jacobian_correlation: continuity: Pearson correlation of the TCP Jacobians at the
            previous and the new configuration must be at least this.
        max_joint_step_rad: continuity: no joint may move more than this between waypoints.
        contact_force_n: force the TCP applies along its z axis (N), e.g. the drape force.
        clearance_m: required clearance of non-contact spheres to the mold (Eq. 10) (m).
        velocity_ratio: share of the datasheet joint speeds the path may use, in (0, 1].
        torque_ratio: share of the datasheet joint torques the path may use, in (0, 1].
        max_iterations: iterations per solver attempt.
        max_restarts: random restarts after a stalled attempt (0 keeps the warm start only).
    """

    position_tol_m: float = 1e-5
    orientation_tol_rad: float = 1e-4
    min_manipulability: float = 0.0
    min_jacobian_correlation: float = 0.9
    max_joint_step_rad: float = np.deg2rad(30.0)
    contact_force_n: float = 0.0
    clearance_m: float = 0.01
    velocity_ratio: float = 1.0
    torque_ratio: float = 1.0
    max_iterations: int = 60
    max_restarts: int = 20

    def __post_init__(self) -> None:
        positive = ("position_tol_m", "orientation_tol_rad", "max_joint_step_rad")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise LayupError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("min_manipulability", "contact_force_n", "clearance_m"):
            if not getattr(self, name) >= 0.0:
                raise LayupError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("velocity_ratio", "torque_ratio"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise LayupError(f"{name} must lie in (0, 1], got {getattr(self, name)}")
        if not -1.0 <= self.min_jacobian_correlation <= 1.0:
            raise LayupError("min_jacobian_correlation must lie in [-1, 1]")
        if self.max_iterations < 1 or self.max_restarts < 0:
            raise LayupError("max_iterations must be >= 1 and max_restarts >= 0")


@dataclass(frozen=True)
class Violation:
    """A violated constraint and by how much it misses its bound.

    ``amount`` is in the constraint's own measure: m (position, collision), rad (orientation,
    cone), manipulability units (singularity), correlation or rad (continuity), s (transition:
    time needed beyond the time available), ratio to the limit minus 1 (velocity, force).
    """

    constraint: Constraint
    amount: float
    detail: str


@dataclass(frozen=True)
class IkResult:
    """Outcome of one constrained IK solve.

    ``q`` (7,) is always within the joint limits: on failure it is the best configuration found
    and ``failed`` names the first violated constraint (in :class:`Constraint` order).
    """

    success: bool
    q: np.ndarray
    violations: tuple[Violation, ...]
    iterations: int
    restarts: int
    position_error_m: float
    orientation_error_rad: float
    manipulability: float

    def __post_init__(self) -> None:
        if self.success == bool(self.violations):
            raise LayupError("an IK result succeeds exactly when it has no violations")

    @property
    def failed(self) -> Constraint | None:
        """The first violated constraint, or None on success."""
        return self.violations[0].constraint if self.violations else None

    @property
    def violation(self) -> float:
        """How far the first violated constraint misses its bound (0 on success)."""
        return self.violations[0].amount if self.violations else 0.0


@dataclass(frozen=True)
class _Context:
    q_prev: np.ndarray | None
    J_prev: np.ndarray | None
    twist: np.ndarray | None
    transition_time_s: float | None
    # J_prev flattened minus its mean, and that vector's norm: the fixed half of Eq.'s
    # Pearson correlation, computed once per solve instead of once per iteration.
    a_prev: np.ndarray | None = None
    na_prev: float = 1.0

    @functools.cached_property
    def kernel_q(self) -> np.ndarray:
        """``q_prev`` for the compiled kernel (zeros when there is none)."""
        return np.zeros(N_JOINTS) if self.q_prev is None else np.array(self.q_prev)

    @functools.cached_property
    def kernel_a(self) -> np.ndarray:
        """``a_prev`` for the compiled kernel (zeros when there is none)."""
        return np.zeros(6 * N_JOINTS) if self.a_prev is None else np.array(self.a_prev)

    @functools.cached_property
    def kernel_twist(self) -> np.ndarray:
        """``twist`` for the compiled kernel (zeros when there is none)."""
        return np.zeros(6) if self.twist is None else np.array(self.twist)

    def correlation(self, J: np.ndarray) -> float:
        """Pearson correlation of ``J`` with the previous waypoint's Jacobian.

        ``a_prev`` is centred, so ``a_prev . (b - mean b) = a_prev . b`` and ``b`` need not
        be centred: three reductions instead of a copy and two (this runs every iteration).
        """
        b = J.ravel()
        sb = float(b.sum())
        var = float(b @ b) - sb * sb / b.size
        return float(self.a_prev @ b) / (self.na_prev * math.sqrt(max(var, 1e-300)))


@dataclass(frozen=True)
class _Flags:
    """Which penalty terms a stage evaluates (set membership is too slow for the inner loop)."""

    singularity: bool
    continuity: bool
    velocity: bool
    force: bool
    collision: bool
    max_step: float

    @functools.cached_property
    def kernel_flags(self) -> np.ndarray:
        """Singularity, continuity, velocity and force as 0/1 for the compiled kernel."""
        return np.array([self.singularity, self.continuity, self.velocity, self.force],
                        dtype=np.int64)  # fmt: skip

    @property
    def pose_only(self) -> bool:
        return not (
            self.singularity or self.continuity or self.velocity or self.force or self.collision
        )


# Penalty weights of the least-squares residuals. Position is in metres; one radian of
# orientation error counts like 0.2 m; constraint penalties are normalised violations.
_W_ORI = 0.2
_W_TASK = np.array([1.0, 1.0, 1.0, _W_ORI, _W_ORI, _W_ORI])
_W_TASK_COL = _W_TASK[:, None]
_W_PEN = 0.2
_BAND = 0.05  # penalties start this far (relative) inside a bound ...
_MARGIN = 0.01  # ... and a stage is done only this far inside it
_BAND_M = 0.005  # the same for clearances (m)
_MARGIN_M = 0.0005
_MAX_STEP = 1.0  # rad per iteration and joint
_MAX_STEP_WARM = 0.3  # the same when a previous waypoint's configuration is known


class ConstrainedIk:
    """Solves Eq. 7 under the constraints of Sec. 7.7.2 for one robot, tool and environment.

    Args:
        robot: the kinematic model (its payload should be the tool's).
        settings: tolerances, process requirements and limits.
        spheres: the sphere model for collision; needed together with ``field``.
        field: the mold's distance field (in the mold frame).
        T_mold_base: pose of the robot base in the mold frame (4, 4).
        sequence: how constraints are applied (Table 7).
        seed: seed or generator for random restarts.
        compiled: run the descent of every stage without the collision term in the compiled
            kernel (:mod:`plans.robot._ik_kernel`); False runs the numpy reference, which
            the tests compare it against.
    """

    def __init__(
        self,
        robot: Iiwa14,
        settings: IkSettings | None = None,
        spheres: SphereModel | None = None,
        field: DistanceField | None = None,
        T_mold_base: np.ndarray | None = None,
        sequence: ConstraintSequence = ConstraintSequence.SUCCESSIVE,
        seed: int | np.random.Generator = 0,
        compiled: bool = True,
    ) -> None:
        if (field is None) != (spheres is None):
            raise LayupError("collision checking needs both a sphere model and a distance field")
        if field is not None and T_mold_base is None:
            raise LayupError("collision checking needs T_mold_base (robot base in mold frame)")
        self.robot = robot
        self.settings = settings or IkSettings()
        self.spheres = spheres
        self.field = field
        self.T_mold_base = None if T_mold_base is None else _rigid("T_mold_base", T_mold_base)
        self.sequence = sequence
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        lim = robot.limits
        self._lo, self._hi = lim.q_min, lim.q_max
        self._qd = lim.qd_max * self.settings.velocity_ratio
        self._tau = lim.tau_max * self.settings.torque_ratio
        self.compiled = bool(compiled)
        if self.compiled:
            st = self.settings
            self._kern_settings = np.concatenate([
                [st.position_tol_m, st.orientation_tol_rad, st.min_manipulability,
                 st.min_jacobian_correlation, st.max_joint_step_rad, st.contact_force_n],
                self._qd, self._tau,
            ])  # fmt: skip
            self._kern_robot = _kernel_robot(robot)
            # Fresh writeable arrays: numba compiles one specialisation per combination of
            # read-only and writeable arguments.
            self._kern_lo, self._kern_hi = np.array(self._lo), np.array(self._hi)
            self._kern_qd = np.array(self._qd)
            # The kernel interpolates voxel fields itself; any other field is checked here.
            self._kern_grid = isinstance(field, VoxelField)
            if self._kern_grid:
                sp = spheres.spheres
                self._kern_spheres = (
                    True, np.array(sp.link, dtype=np.int64), np.array(sp.centers_link, float),
                    np.array(sp.radii, float), np.array(self._required_clearance()),
                    np.array(self.T_mold_base), field.sdf, np.array(field.origin, float),
                    float(field.resolution), float(field.floor_z),
                )  # fmt: skip
            else:
                self._kern_spheres = (
                    False, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                    np.eye(4), np.zeros((2, 2, 2), np.float32), np.zeros(3), 1.0, -np.inf,
                )  # fmt: skip

    # -- public API ---------------------------------------------------------------------

    def solve(
        self,
        target: IkTarget,
        q_guess: np.ndarray,
        q_prev: np.ndarray | None = None,
        twist: np.ndarray | None = None,
        transition_time_s: float | None = None,
    ) -> IkResult:
        """Solve one waypoint.

        Args:
            target: the waypoint and its TCP.
            q_guess: initial guess (7,), typically the previous waypoint's solution.
            q_prev: previous waypoint's configuration (7,), enabling continuity and, with
                ``transition_time_s``, the transition velocity constraint (Eq. 9).
            twist: TCP twist (6,) (m/s, rad/s; linear then angular, base frame) the robot must
                be able to produce here, enabling the instantaneous velocity constraint.
            transition_time_s: time to move from the previous waypoint to this one (s).

        Returns:
            The result; ``success`` only when every enabled constraint holds.
        """
        ctx = self._context(q_prev, twist, transition_time_s)
        q = np.clip(np.asarray(q_guess, dtype=float).reshape(N_JOINTS), self._lo, self._hi)
        if self.compiled and self.sequence is ConstraintSequence.SUCCESSIVE:
            fast = self._solve_first_attempts(target, q, ctx)
            if fast is not None:
                return fast
        iterations = restarts = 0
        # Whether every stage ended done (solver margins imply the exact bounds) and the
        # collision was covered by one of them or checked: then the final check can only
        # confirm, and is skipped.
        proven, collision_checked = True, self.field is None
        for k, active in enumerate(_stages(self.sequence)):
            if Constraint.COLLISION in active and self.field is None:
                active = active - {Constraint.COLLISION}
            if k == 2 and not self._collides(q):
                collision_checked = True
                break  # sequence 3 only re-solves with collision when there is one
            q_stage, it, rs, done = self._solve_stage(target, q, ctx, active, first=(k == 0))
            iterations += it
            restarts += rs
            proven &= done
            collision_checked |= done and Constraint.COLLISION in active
            # ``done`` holds with the solver's margins, so it implies the exact bounds.
            if done or not self._violations(q_stage, target, ctx, active):
                q = q_stage
                continue
            proven = False
            # A later stage that loses the pose (e.g. the transition box of Eq. 9 excludes
            # it) is reported from the previous stage's pose-meeting configuration, so the
            # failure names the added constraint rather than the pose.
            if k == 0 or not self._pose_met(q, target) or self._pose_met(q_stage, target):
                q = q_stage
            break
        return self._result(target, q, ctx, iterations, restarts, proven and collision_checked)

    def load_kernels(self, target: IkTarget, q: np.ndarray) -> None:
        """Load the compiled kernels for this solver's argument types now (once a process).

        A first call otherwise loads them from numba's cache (0.1-0.3 s), or compiles them
        after a change of their source. Solving nothing is changed by this.
        """
        if not self.compiled:
            return
        q = np.clip(np.asarray(q, dtype=float), self._lo, self._hi)
        ctx = self._context(q, np.zeros(6), 0.01)
        flags = _Flags(True, True, True, True, False, _MAX_STEP_WARM)
        self._done(target, q, ctx, flags)
        self._lm(target, q, ctx, flags, self._lo, self._hi)
        if self.sequence is ConstraintSequence.SUCCESSIVE:
            self._solve_first_attempts(target, q, ctx)

    def _solve_first_attempts(
        self, target: IkTarget, q: np.ndarray, ctx: _Context
    ) -> IkResult | None:
        """Sequence 3 in one compiled call when every stage's first attempt is done.

        Most waypoints of a path are: their predecessor's configuration is a close start.
        None otherwise (a stage needs a restart, or the collision stage): then :meth:`solve`
        runs as before, and as the first attempts draw no random numbers, it repeats them.
        """
        s = self.settings
        T7, goal, cone = self._kernel_target(target)
        centre = self._kernel_target(target._centre)[1]
        ok, q, iterations, perr, oerr, sigma = _kern.solve_first_attempts(
            q, self._kern_lo, self._kern_hi, self._kern_qd, s.max_iterations,
            s.min_manipulability > 0.0, self._kern_robot, T7, goal, centre, cone,
            ctx.kernel_q, ctx.kernel_a, ctx.na_prev, ctx.kernel_twist,
            -1.0 if ctx.transition_time_s is None else float(ctx.transition_time_s),
            ctx.q_prev is not None, ctx.twist is not None, self._kern_settings,
            *self._kern_spheres,
        )  # fmt: skip
        if not ok or (self.field is not None and not self._kern_grid and self._collides(q)):
            return None
        q.setflags(write=False)
        return IkResult(True, q, (), int(iterations), 0, float(perr), float(oerr), float(sigma))

    def _pose_met(self, q: np.ndarray, target: IkTarget) -> bool:
        pose = {Constraint.POSITION, Constraint.ORIENTATION, Constraint.TOLERANCE_CONE}
        none = _Context(None, None, None, None)
        return not any(v.constraint in pose for v in self._violations(q, target, none, _POSE))

    def check(
        self,
        q: np.ndarray,
        target: IkTarget,
        q_prev: np.ndarray | None = None,
        twist: np.ndarray | None = None,
        transition_time_s: float | None = None,
    ) -> tuple[Violation, ...]:
        """Return every violated constraint at ``q`` (exact bounds, no solver margins)."""
        ctx = self._context(q_prev, twist, transition_time_s)
        return self._violations(np.asarray(q, dtype=float), target, ctx, None)

    # -- stages --------------------------------------------------------------------------

    def _context(
        self, q_prev: np.ndarray | None, twist: np.ndarray | None, dt: float | None
    ) -> _Context:
        J_prev = a_prev = None
        na_prev = 1.0
        if q_prev is not None:
            q_prev = np.asarray(q_prev, dtype=float).reshape(N_JOINTS)
            J_prev = self.robot.jacobian(q_prev)
            a_prev = J_prev.ravel() - J_prev.mean()
            na_prev = math.sqrt(float(a_prev @ a_prev))
        if twist is not None:
            twist = np.asarray(twist, dtype=float).reshape(6)
            if not np.all(np.isfinite(twist)):
                raise LayupError("twist must be finite")
        if dt is not None and not dt > 0.0:
            raise LayupError(f"transition_time_s must be positive, got {dt}")
        return _Context(q_prev, J_prev, twist, dt, a_prev, na_prev)

    def _bounds(self, ctx: _Context, active: frozenset[Constraint]) -> tuple[np.ndarray, ...]:
        lo, hi = self._lo, self._hi
        if Constraint.TRANSITION in active and ctx.q_prev is not None and ctx.transition_time_s:
            # Eq. 9 is a box around the previous configuration: enforce it exactly.
            reach = self._qd * ctx.transition_time_s
            lo = np.maximum(lo, ctx.q_prev - reach)
            hi = np.minimum(hi, ctx.q_prev + reach)
            if np.any(lo > hi):  # previous configuration outside limits: keep limits only
                lo, hi = self._lo, self._hi
        return lo, hi

    def _solve_stage(
        self,
        target: IkTarget,
        q0: np.ndarray,
        ctx: _Context,
        active: frozenset[Constraint],
        first: bool,
    ) -> tuple[np.ndarray, int, int, bool]:
        """Run the solver from ``q0``, then from restarts until the stage is done.

        The first stage of a cold solve alternates restarts near ``q0`` with uniform ones over
        the bounds; a waypoint that follows another (continuity active) and later stages
        refine an existing solution and restart only near it, a few times: a uniform restart
        lands on another branch, which the continuity constraint rejects anyway. Local
        restarts also break symmetric saddles that stall any local method. A cold attempt
        that ends with joint 1, 3, 5 or 7 on a limit restarts first from the flips of its
        configuration that turn that joint away (:func:`unjamming_flips`).
        """
        s = self.settings
        lo, hi = self._bounds(ctx, active)
        best_q, best_rank = None, (3, np.inf)
        iterations = 0
        cold = first and ctx.q_prev is None
        restarts = s.max_restarts if cold else min(s.max_restarts, 3)
        q_start = q = np.clip(q0, lo, hi)
        flags = _Flags(
            singularity=Constraint.SINGULARITY in active and s.min_manipulability > 0.0,
            continuity=Constraint.CONTINUITY in active and ctx.q_prev is not None,
            velocity=Constraint.VELOCITY in active and ctx.twist is not None,
            force=Constraint.FORCE in active,
            collision=Constraint.COLLISION in active and self.field is not None,
            # Long steps reach a far target sooner; near a previous waypoint short ones keep
            # the solver on the same branch.
            max_step=_MAX_STEP if ctx.q_prev is None else _MAX_STEP_WARM,
        )
        flips: list[np.ndarray] = []
        flipped = False
        for attempt in range(restarts + 1):
            if attempt > 0 and flips:
                q = np.clip(flips.pop(0), lo, hi)
            elif attempt > 0 and cold and attempt % 2 == 1:
                q = self.rng.uniform(lo, hi)
            elif attempt > 0:
                q = np.clip(q_start + self.rng.normal(0.0, 0.25, N_JOINTS), lo, hi)
            if target.cone_rad is not None:
                if self._done(target, q, ctx, flags):
                    return q, iterations, attempt, True
                # Aim at the cone's centre first: the 6-D problem converges in fewer steps,
                # and the tolerance is then only spent where a constraint needs it.
                q, _, it, _ = self._lm(target._centre, q, ctx, flags, lo, hi)
                iterations += it
            q, rank, it, done = self._lm(target, q, ctx, flags, lo, hi)
            iterations += it
            if rank < best_rank:
                best_q, best_rank = q, rank
            if done:
                return q, iterations, attempt, True
            if cold and not flipped:
                # A joint of 340-350 deg range that the descent drove into a limit stays
                # there under local restarts; the same flange pose with that joint half a
                # turn away (a shoulder, elbow or wrist flip) is the next start instead.
                flips = unjamming_flips(q, q, lo, hi)[:2]
                flipped = bool(flips)
        return best_q, iterations, restarts, False

    def _lm(
        self,
        target: IkTarget,
        q: np.ndarray,
        ctx: _Context,
        active: _Flags,
        lo: np.ndarray,
        hi: np.ndarray,
    ) -> tuple[np.ndarray, tuple[int, float], int, bool]:
        """Damped least squares with task priority; returns (q, rank, iterations, done).

        The pose task takes a Levenberg-Marquardt step; violated constraints are then reduced
        within the task's null space, so a constraint that the redundancy can satisfy never
        trades off pose accuracy, and one it cannot shows up as that constraint failing.
        """
        if self.compiled and not active.collision:
            # Fresh writeable arrays throughout: numba compiles one specialisation per
            # read-only/writeable combination of its arguments.
            q, kind, value, it, done = _kern.lm(
                np.array(q, dtype=float), np.array(lo), np.array(hi), self.settings.max_iterations,
                active.max_step, *self._kernel_args(target, ctx, active),
            )  # fmt: skip
            return q, (int(kind), float(value)), int(it), bool(done)
        r, Jr, h, G, done, task_ok = self._residuals(target, q, ctx, active)
        hh = float(h @ h) if len(h) else 0.0
        cost = float(r @ r) + hh
        # The descent trades pose against penalties; remember the best state visited, ranked
        # met pose with the smallest penalty first, then the smallest error.
        best_q, best_rank = q, ((1, hh) if task_ok else (2, cost))
        lam = 1e-3
        slow = 0
        it = 0
        for it in range(1, self.settings.max_iterations + 1):  # noqa: B007
            if done:
                return q, (0, 0.0), it - 1, True
            g = Jr.T @ r
            A = Jr.T @ Jr
            has_c = len(h) > 0
            if has_c:
                gc = G.T @ h
            # Joints on a bound whose descent direction points outward are held (active set).
            at_lo, at_hi = q <= lo, q >= hi
            held = _NONE_HELD
            if at_lo.any() or at_hi.any():
                push = g + gc if has_c else g
                held = (at_lo & (push > 0.0)) | (at_hi & (push < 0.0))
            if held is not _NONE_HELD and held.any():
                A[held, :] = 0.0
                A[:, held] = 0.0
                A[held, held] = 1.0
                g[held] = 0.0
                if has_c:
                    G = G.copy()
                    G[:, held] = 0.0
            improved = False
            N = None
            while lam < 1e6:
                Ad = A + lam * _EYE7
                dq = _spd_solve(Ad, g)
                if has_c:
                    if N is None:
                        # The exact null space of the task: constraints never trade off pose.
                        Jt = Jr.copy()
                        Jt[:, held] = 0.0
                        N = _null_projector(Jt)
                    if held is not _NONE_HELD and held.any():
                        N[held, :] = 0.0
                        N[:, held] = 0.0
                    P = G @ N
                    hc = h - G @ dq
                    dq2 = _spd_solve(P.T @ P + (lam + 1e-6) * _EYE7, P.T @ hc)
                    dq = dq + N @ dq2
                step = float(np.abs(dq).max())
                if step > active.max_step:  # trust region
                    dq *= active.max_step / step
                q_new = np.minimum(np.maximum(q - dq, lo), hi)
                r_new, Jr_new, h_new, G_new, done_new, task_ok_new = self._residuals(
                    target, q_new, ctx, active
                )
                hh_new = float(h_new @ h_new) if len(h_new) else 0.0
                cost_new = float(r_new @ r_new) + hh_new
                if cost_new < cost:
                    slow = slow + 1 if cost - cost_new < 1e-3 * cost else 0
                    q, r, Jr, h, G = q_new, r_new, Jr_new, h_new, G_new
                    cost, done, task_ok = cost_new, done_new, task_ok_new
                    rank = (1, hh_new) if task_ok else (2, cost)
                    if rank < best_rank:
                        best_q, best_rank = q, rank
                    lam = max(lam * 0.2, 1e-9)
                    improved = True
                    break
                lam *= 8.0
            # A stalled descent is a local minimum: give the restart its budget instead.
            if not improved or step < 1e-12 or (slow >= 4 and not done):
                break
        if done:
            return q, (0, 0.0), it, True
        return best_q, best_rank, it, False

    def _done(self, target: IkTarget, q: np.ndarray, ctx: _Context, active: _Flags) -> bool:
        """Whether ``q`` already ends the stage (task within tolerance, no penalty active)."""
        if self.compiled and not active.collision:
            r, Jr = np.empty(7), np.empty((7, N_JOINTS))
            h, G = np.empty(_kern.MAX_PENALTY_ROWS), np.empty((_kern.MAX_PENALTY_ROWS, N_JOINTS))
            args = self._kernel_args(target, ctx, active)
            return bool(_kern.residuals(np.array(q, dtype=float), *args, r, Jr, h, G)[2])
        return self._residuals(target, q, ctx, active)[4]

    def _kernel_target(self, target: IkTarget) -> tuple:
        """The TCP in the link-7 frame, the target frames and the cone, for the kernel."""
        k = target.__dict__.get("_kernel")
        if k is None:
            Mtb = target._M_target_base
            k = (
                self.robot.T_link7_flange @ target.T_flange_tcp,
                (np.array(target.T_base_target), np.array(Mtb.rotation),
                 np.array(Mtb.translation)),
                -1.0 if target.cone_rad is None else float(target.cone_rad),
            )  # fmt: skip
            object.__setattr__(target, "_kernel", k)  # derived data, not state
        return k

    def _kernel_args(self, target: IkTarget, ctx: _Context, active: _Flags) -> tuple:
        """The compiled kernel's arguments after ``q`` for this target, context and stage."""
        T7, goal, cone = self._kernel_target(target)
        return (
            self._kern_robot, T7, goal, cone, active.kernel_flags,
            ctx.kernel_q, ctx.kernel_a, ctx.na_prev, ctx.kernel_twist, self._kern_settings,
        )  # fmt: skip

    # -- residuals -------------------------------------------------------------------------

    def _residuals(
        self,
        target: IkTarget,
        q: np.ndarray,
        ctx: _Context,
        active: _Flags,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool, bool]:
        """Task residuals and Jacobian, constraint penalties and Jacobian, done, task met.

        The task is the pose error of Eq. 7 with the tolerance cone; the penalties are the
        active one-sided constraint violations, normalised. ``done`` means the task is within
        tolerance and no penalty is active.
        """
        s = self.settings
        if target.cone_rad is None:
            M, J_local = self.robot.kinematics_local(q, target.T_flange_tcp)
            # The SE(3) error in the target frame; log6 vanishes exactly at the target pose.
            dM = target._M_target_base * M
            e = pin.log6(dM).vector
            r = e * _W_TASK
            Jr = _W_TASK_COL * (pin.Jlog6(dM) @ J_local)
            dp = dM.translation
            ok = math.sqrt(float(dp @ dp)) <= s.position_tol_m and (
                math.sqrt(float(e[3:] @ e[3:])) <= s.orientation_tol_rad
            )
            if active.pose_only:
                return r, Jr, _NO_ROWS, _NO_JAC, ok, ok
            R = M.rotation
            J = np.empty((6, N_JOINTS))
            J[:3] = R @ J_local[:3]
            J[3:] = R @ J_local[3:]
        else:
            M, J = self.robot.kinematics_se3(q, target.T_flange_tcp)
            R = M.rotation
            Tt = target.T_base_target
            Jw = J[3:]
            dp = M.translation - Tt[:3, 3]
            y, yt = R[:, 1], Tt[:3, 1]
            # The cone angle and its axis in plain floats: this runs every iteration.
            zx, zy, zz = R[:, 2].tolist()
            tx, ty, tz = Tt[:3, 2].tolist()
            cx, cy, cz = zy * tz - zz * ty, zz * tx - zx * tz, zx * ty - zy * tx
            sin_phi = math.sqrt(cx * cx + cy * cy + cz * cz)
            phi = math.atan2(sin_phi, zx * tx + zy * ty + zz * tz)
            limit = target.cone_rad * (1.0 - _MARGIN)
            m = 7 if phi > limit else 6
            r = np.empty(m)
            Jr = np.empty((m, N_JOINTS))
            r[:3] = dp
            r[3:6] = _W_ORI * (y - yt)
            Jr[:3] = J[:3]
            Jr[3:6] = -_W_ORI * (skew(y) @ Jw)
            ok = math.sqrt(float(dp @ dp)) <= s.position_tol_m and (
                float(angle_between(y, yt)) <= s.orientation_tol_rad
            )
            if m == 7:
                ok = False
                # d phi = -n . omega with n the unit normal of the plane of z and z_target.
                inv = 1.0 / max(sin_phi, 1e-12)
                n = np.array([cx * inv, cy * inv, cz * inv])
                r[6] = _W_ORI * (phi - limit)
                Jr[6] = -_W_ORI * (n @ Jw)
        if active.pose_only:
            return r, Jr, _NO_ROWS, _NO_JAC, ok, ok
        # Each constraint contributes penalty rows once it comes within a band of its bound
        # (so the solver sees it before crossing it), but only a crossing of the bound less a
        # small margin keeps the stage from being done.
        rows: list[np.ndarray] = []
        jacs: list[np.ndarray] = []
        hard = False
        dJ = None
        if active.singularity:
            sigma = manipulability_single(J)
            want = s.min_manipulability * (1.0 + _BAND)
            if sigma < want:
                hard |= sigma < s.min_manipulability * (1.0 + _MARGIN)
                dJ = jacobian_derivatives(J)
                sigma, dsigma = manipulability_gradient(J, dJ)
                scale = _W_PEN / s.min_manipulability
                rows.append(np.array([scale * (want - sigma)]))
                jacs.append(-scale * dsigma[None])
        if active.continuity:
            step = q - ctx.q_prev
            ratio = np.abs(step) / s.max_joint_step_rad
            bad = ratio > 1.0 - _BAND
            if bad.any():
                hard |= bool(np.any(ratio > 1.0 - _MARGIN))
                rows.append(_W_PEN * (ratio[bad] - (1.0 - _BAND)))
                jacs.append(_W_PEN * np.diag(np.sign(step) / s.max_joint_step_rad)[bad])
            c_min = s.min_jacobian_correlation
            want = min(c_min + _BAND * (1.0 - c_min), 1.0)
            corr = ctx.correlation(J)
            if corr < want:
                hard |= corr < min(c_min + _MARGIN * (1.0 - c_min), 1.0)
                if dJ is None:
                    dJ = jacobian_derivatives(J)
                corr, dcorr = _correlation_gradient(ctx.J_prev, J, dJ)
                scale = _W_PEN / max(1.0 - c_min, 1e-3)
                rows.append(np.array([scale * (want - corr)]))
                jacs.append(-scale * dcorr[None])
        if active.velocity:
            qd = pinv_apply(J, ctx.twist)
            ratio = np.abs(qd) / self._qd
            bad = ratio > 1.0 - _BAND
            if bad.any():
                hard |= bool(np.any(ratio > 1.0 - _MARGIN))
                if dJ is None:
                    dJ = jacobian_derivatives(J)
                qd, dqd = _pinv_velocity_gradient(J, dJ, ctx.twist)
                rows.append(_W_PEN * (ratio[bad] - (1.0 - _BAND)))
                jacs.append(_W_PEN * (np.sign(qd)[:, None] * dqd / self._qd[:, None])[bad])
        if active.force:
            F = np.zeros(6)
            F[:3] = s.contact_force_n * R[:, 2]
            tau = self.robot.gravity_torques(q) + J.T @ F
            ratio = np.abs(tau) / self._tau
            bad = ratio > 1.0 - _BAND
            if bad.any():
                hard |= bool(np.any(ratio > 1.0 - _MARGIN))
                if dJ is None:
                    dJ = jacobian_derivatives(J)
                tau, dtau = self._torque_gradient(q, J, dJ, R[:, 2])
                rows.append(_W_PEN * (ratio[bad] - (1.0 - _BAND)))
                jacs.append(_W_PEN * (np.sign(tau)[:, None] * dtau / self._tau[:, None])[bad])
        if active.collision:
            clr, dclr = self.spheres.clearance_and_jacobian(q, self.field, self.T_mold_base)
            need = self._required_clearance()
            # Contact spheres touch the part by design: no band, or pressing would count.
            contact = self.spheres.spheres.contact
            short = need + np.where(contact, 0.0, _BAND_M) - clr
            bad = short > 0.0
            if bad.any():
                hard |= bool(np.any(need + np.where(contact, 0.0, _MARGIN_M) - clr > 0.0))
                rows.append(_W_PEN / _BAND_M * short[bad])
                jacs.append(-_W_PEN / _BAND_M * dclr[bad])
        if not rows:
            return r, Jr, _NO_ROWS, _NO_JAC, ok, ok
        return r, Jr, np.concatenate(rows), np.concatenate(jacs, axis=0), ok and not hard, ok

    def _required_clearance(self) -> np.ndarray:
        return np.where(self.spheres.spheres.contact, 0.0, self.settings.clearance_m)

    def _torque_gradient(
        self, q: np.ndarray, J: np.ndarray, dJ: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Joint torques g(q) + J^T F for the contact force along the TCP z, and d tau/dq."""
        f = self.settings.contact_force_n
        F = np.zeros(6)
        F[:3] = f * z
        tau = self.robot.gravity_torques(q) + J.T @ F
        dtau = self.robot.gravity_torques_derivative(q)
        if f > 0.0:
            dtau = dtau + np.einsum("irc,r->ci", dJ, F)
            dF = f * cross3(J[3:].T, z[None, :])  # (7, 3): dF_i = f * (z_i x z)
            dtau = dtau + J[:3].T @ dF.T
        return tau, dtau

    def _clearance(self, q: np.ndarray) -> np.ndarray:
        """Sphere clearances at ``q``; the last one is kept, as the final check repeats it."""
        key = q.tobytes()
        hit = self.__dict__.get("_clr_last")
        if hit is not None and hit[0] == key:
            return hit[1]
        clr = self.spheres.clearance(q, self.field, self.T_mold_base)
        self._clr_last = (key, clr)
        return clr

    def _collides(self, q: np.ndarray) -> bool:
        if self.field is None:
            return False
        return bool(np.any(self._clearance(q) < self._required_clearance()))

    # -- exact evaluation ------------------------------------------------------------------

    def _violations(
        self,
        q: np.ndarray,
        target: IkTarget,
        ctx: _Context,
        only: frozenset[Constraint] | None,
    ) -> tuple[Violation, ...]:
        s = self.settings
        out: list[Violation] = []

        def want(c: Constraint) -> bool:
            return only is None or c in only

        lim = self.robot.limits
        excess = np.maximum(lim.q_min - q, q - lim.q_max)
        if np.any(excess > 1e-12):
            j = int(np.argmax(excess))
            out.append(Violation(Constraint.JOINT_LIMITS, float(excess[j]), f"joint {j + 1}"))
        T, J = self.robot.kinematics(q, target.T_flange_tcp)
        self._kin_last = (q.tobytes() + target.T_flange_tcp.tobytes(), T, J)
        Tt = target.T_base_target
        R = T[:3, :3]
        perr = float(np.linalg.norm(T[:3, 3] - Tt[:3, 3]))
        if perr > s.position_tol_m:
            out.append(Violation(Constraint.POSITION, perr - s.position_tol_m, f"{perr:.3g} m"))
        if target.cone_rad is None:
            oerr = float(np.linalg.norm(pin.log3(R @ Tt[:3, :3].T)))
        else:
            oerr = float(angle_between(R[:, 1], Tt[:3, 1]))
        if oerr > s.orientation_tol_rad:
            out.append(
                Violation(Constraint.ORIENTATION, oerr - s.orientation_tol_rad, f"{oerr:.3g} rad")
            )
        if target.cone_rad is not None:
            phi = float(angle_between(R[:, 2], Tt[:3, 2]))
            if phi > target.cone_rad + 1e-12:
                out.append(
                    Violation(
                        Constraint.TOLERANCE_CONE,
                        phi - target.cone_rad,
                        f"z axis {np.rad2deg(phi):.2f} deg off, cone "
                        f"{np.rad2deg(target.cone_rad):.2f} deg",
                    )
                )
        if want(Constraint.SINGULARITY) and s.min_manipulability > 0.0:
            sigma = float(manipulability_single(J))
            if sigma < s.min_manipulability:
                out.append(
                    Violation(
                        Constraint.SINGULARITY,
                        s.min_manipulability - sigma,
                        f"manipulability {sigma:.4g} < {s.min_manipulability:.4g}",
                    )
                )
        if want(Constraint.CONTINUITY) and ctx.q_prev is not None:
            step = float(np.max(np.abs(q - ctx.q_prev)))
            corr = ctx.correlation(J)
            if step > s.max_joint_step_rad:
                out.append(
                    Violation(
                        Constraint.CONTINUITY,
                        step - s.max_joint_step_rad,
                        f"joint step {np.rad2deg(step):.1f} deg",
                    )
                )
            elif corr < s.min_jacobian_correlation:
                out.append(
                    Violation(
                        Constraint.CONTINUITY,
                        s.min_jacobian_correlation - corr,
                        f"Jacobian correlation {corr:.3f}",
                    )
                )
        if want(Constraint.TRANSITION) and ctx.q_prev is not None and ctx.transition_time_s:
            need = float(np.max(np.abs(q - ctx.q_prev) / self._qd))
            if need > ctx.transition_time_s * (1.0 + 1e-9):
                out.append(
                    Violation(
                        Constraint.TRANSITION,
                        need - ctx.transition_time_s,
                        f"needs {need:.3g} s, has {ctx.transition_time_s:.3g} s",
                    )
                )
        if want(Constraint.VELOCITY) and ctx.twist is not None:
            qd = pinv_apply(J, ctx.twist)
            ratio = np.abs(qd) / self._qd
            j = int(np.argmax(ratio))
            if ratio[j] > 1.0:
                out.append(
                    Violation(Constraint.VELOCITY, float(ratio[j] - 1.0), f"joint {j + 1}")
                )
        if want(Constraint.FORCE):
            F = np.zeros(6)
            F[:3] = s.contact_force_n * R[:, 2]
            tau = self.robot.gravity_torques(q) + J.T @ F
            ratio = np.abs(tau) / self._tau
            j = int(np.argmax(ratio))
            if ratio[j] > 1.0:
                out.append(
                    Violation(
                        Constraint.FORCE,
                        float(ratio[j] - 1.0),
                        f"joint {j + 1} torque {tau[j]:.1f} N m",
                    )
                )
        if want(Constraint.COLLISION) and self.field is not None:
            clr = self._clearance(q)
            short = self._required_clearance() - clr
            k = int(np.argmax(short))
            if short[k] > 0.0:
                out.append(
                    Violation(
                        Constraint.COLLISION,
                        float(short[k]),
                        f"sphere {k} on link {self.spheres.spheres.link[k]} "
                        f"clearance {clr[k] * 1e3:.1f} mm",
                    )
                )
        return tuple(out)

    def _result(
        self,
        target: IkTarget,
        q: np.ndarray,
        ctx: _Context,
        iterations: int,
        restarts: int,
        proven: bool = False,
    ) -> IkResult:
        violations = () if proven else self._violations(q, target, ctx, None)
        hit = self.__dict__.get("_kin_last")
        if hit is not None and hit[0] == q.tobytes() + target.T_flange_tcp.tobytes():
            T, J = hit[1], hit[2]
        else:
            T, J = self.robot.kinematics(q, target.T_flange_tcp)
        Tt = target.T_base_target
        if target.cone_rad is None:
            oerr = float(np.linalg.norm(pin.log3(T[:3, :3] @ Tt[:3, :3].T)))
        else:
            oerr = float(angle_between(T[:3, 1], Tt[:3, 1]))
        q = q.copy()
        q.setflags(write=False)
        return IkResult(
            success=not violations,
            q=q,
            violations=violations,
            iterations=iterations,
            restarts=restarts,
            position_error_m=float(np.linalg.norm(T[:3, 3] - Tt[:3, 3])),
            orientation_error_rad=oerr,
            manipulability=float(manipulability_single(J)),
        )


_EYE7 = np.eye(N_JOINTS)


def warm_kernels() -> None:
    """Compile the IK's kernels into numba's cache (or load them from it).

    Their first compilation takes about a minute on two cores; the environment's bootstrap
    runs this once, so the first plan does not.
    """
    from plans.distance import DistanceField as Grid

    robot = Iiwa14()
    occupied = np.zeros((4, 4, 4), dtype=bool)
    occupied[:, :, 0] = True
    grid = Grid.from_occupancy(occupied, np.array([-0.1, -0.1, -0.1]), 0.1)
    grid.distance(np.zeros((1, 3)))
    spheres = SphereModel(robot)
    q = np.full(N_JOINTS, 0.2)
    target = IkTarget(robot.kinematics(np.full(N_JOINTS, 0.3))[0], np.eye(4), 0.2)
    for voxels in (None, grid):
        ik = ConstrainedIk(robot, IkSettings(min_manipulability=0.01),
                           None if voxels is None else spheres, voxels,
                           None if voxels is None else np.eye(4))  # fmt: skip
        ik.load_kernels(target, q)


def _kernel_robot(robot: Iiwa14) -> tuple[np.ndarray, ...]:
    """The compiled kernel's robot model: joint placements, link masses and centres, gravity."""
    k = robot.__dict__.get("_ik_kernel_model")
    if k is None:
        model = robot.pinocchio_model
        inertias = [model.inertias[j] for j in range(1, N_JOINTS + 1)]
        k = (
            np.ascontiguousarray(robot._R_place),
            np.ascontiguousarray(robot._p_place),
            np.array([I.mass for I in inertias]),
            np.array([I.lever for I in inertias]),
            np.array(model.gravity.linear, dtype=float),
        )
        robot.__dict__["_ik_kernel_model"] = k
    return k


def _spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve A x = b for a symmetric positive definite 7x7 A (LAPACK Cholesky, low overhead)."""
    _, x, info = _dposv(A, b)
    if info != 0:
        return np.linalg.lstsq(A, b, rcond=None)[0]
    return x


def pinv_apply(J: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Return ``J^+ v`` (7,) for a Jacobian (6, 7): the least-norm joint rates for twist v.

    J^T (J J^T)^-1 v by a Cholesky solve, much cheaper than ``lstsq``; a rank-deficient J
    falls back to the least-squares solution.
    """
    _, y, info = _dposv(J @ J.T, v)
    if info != 0:
        return np.linalg.lstsq(J, v, rcond=None)[0]
    return J.T @ y


_NONE_HELD = np.zeros(N_JOINTS, dtype=bool)
_NONE_HELD.setflags(write=False)
_NO_ROWS = np.zeros(0)
_NO_ROWS.setflags(write=False)
_NO_JAC = np.zeros((0, N_JOINTS))
_NO_JAC.setflags(write=False)


def _null_projector(J: np.ndarray, rcond: float = 1e-6) -> np.ndarray:
    """``I - pinv(J) J`` (7, 7), the projector onto J's null space, from one SVD.

    ``pinv(J) J = V_r V_r^T`` over the right singular vectors whose singular values exceed
    ``rcond`` times the largest (``np.linalg.pinv``'s cut-off): the same matrix without
    forming the pseudo-inverse (about a third of ``pinv``'s time).
    """
    _, sv, vt = np.linalg.svd(J, full_matrices=False)
    vr = vt[sv > rcond * sv[0]] if sv.size else vt[:0]
    return _EYE7 - vr.T @ vr


def _correlation_gradient(
    A: np.ndarray, B: np.ndarray, dB: np.ndarray
) -> tuple[float, np.ndarray]:
    """Pearson correlation of two Jacobians and its gradient w.r.t. q through B = J(q)."""
    a = A.ravel() - A.mean()
    b = B.ravel() - B.mean()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    corr = float(a @ b / (na * nb))
    G = (a / (na * nb) - corr * b / nb**2).reshape(B.shape)
    return corr, np.einsum("irc,rc->i", dB, G)


def _pinv_velocity_gradient(
    J: np.ndarray, dJ: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Joint velocity J^+ v (7,) and its derivative w.r.t. q, (7 joints, 7 q)."""
    M = np.linalg.inv(J @ J.T)
    y = M @ v
    qd = J.T @ y
    a = np.einsum("irc,c->ir", dJ, qd)  # dJ_i qd
    b = np.einsum("irc,r->ic", dJ, y)  # dJ_i^T y
    dy = -(a + b @ J.T) @ M
    dqd = b + dy @ J  # row i: d qd / d q_i
    return qd, dqd.T


@dataclass(frozen=True)
class PathResult:
    """Outcome of solving a waypoint sequence.

    Attributes:
        success: every waypoint solved under every constraint.
        q: configurations (n, 7) of the solved prefix; rows after the first failure are NaN.
        results: the per-waypoint results up to and including the last attempted one.
        first_failure: index of the first failing waypoint, or None.
    """

    success: bool
    q: np.ndarray
    results: tuple[IkResult, ...]
    first_failure: int | None

    @property
    def failed(self) -> Constraint | None:
        """The constraint that failed at the first failing waypoint."""
        if self.first_failure is None:
            return None
        return self.results[self.first_failure].failed


def path_twists(
    targets: Sequence[IkTarget], speed_mps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Return each waypoint's TCP twist (n, 6) and transition time from its predecessor (n,).

    The twist points from waypoint i to i + 1 at ``speed_mps`` (the last one repeats the
    previous segment); transition time i is the segment length to waypoint i over the speed
    (0 for the first waypoint).
    """
    if not speed_mps > 0.0:
        raise LayupError(f"speed_mps must be positive, got {speed_mps}")
    n = len(targets)
    T = np.array([t.T_base_target for t in targets])
    P = T[:, :3, 3]
    twists = np.zeros((n, 6))
    dts = np.zeros(n)
    if n < 2:
        return twists, dts
    dts[1:] = np.linalg.norm(P[1:] - P[:-1], axis=1) / speed_mps
    # Waypoint i's twist runs from a = i to b = i + 1; the last one repeats the segment before.
    a = np.arange(n)
    a[-1] = n - 2
    b = a + 1
    ok = dts[b] > 0.0
    a, b = a[ok], b[ok]
    rel = T[b, :3, :3] @ np.swapaxes(T[a, :3, :3], 1, 2)
    twists[ok, :3] = (P[b] - P[a]) / dts[b][:, None]
    twists[ok, 3:] = log3_batch(rel) / dts[b][:, None]
    return twists, dts


def solve_path(
    ik: ConstrainedIk,
    targets: Sequence[IkTarget],
    q_start: np.ndarray,
    speed_mps: float | None = None,
    max_failures: int = 1,
) -> PathResult:
    """Solve a waypoint sequence with warm starts from the previous waypoint.

    Args:
        ik: the configured solver.
        targets: waypoints in path order.
        q_start: initial guess for the first waypoint (7,).
        speed_mps: Cartesian TCP speed along the path; enables the instantaneous and
            transition velocity constraints.
        max_failures: stop after this many failed waypoints (the paper stops a placement
            sample after two). A failed waypoint's best configuration still seeds the next.

    Returns:
        The path result; ``first_failure`` and ``failed`` name where and why it failed.
    """
    if not targets:
        raise LayupError("a path needs at least one waypoint")
    if max_failures < 1:
        raise LayupError("max_failures must be >= 1")
    if speed_mps is not None:
        twists, dts = path_twists(targets, speed_mps)
    n = len(targets)
    Q = np.full((n, N_JOINTS), np.nan)
    results: list[IkResult] = []
    first_failure = None
    failures = 0
    q_guess = np.asarray(q_start, dtype=float)
    q_prev = None
    for i, target in enumerate(targets):
        twist = twists[i] if speed_mps is not None else None
        dt = dts[i] if (speed_mps is not None and i > 0 and dts[i] > 0.0) else None
        res = ik.solve(target, q_guess, q_prev=q_prev, twist=twist, transition_time_s=dt)
        results.append(res)
        if res.success:
            Q[i] = res.q
        else:
            failures += 1
            if first_failure is None:
                first_failure = i
            if failures >= max_failures:
                break
        q_guess = q_prev = res.q
    Q.setflags(write=False)
    return PathResult(first_failure is None, Q, tuple(results), first_failure)
