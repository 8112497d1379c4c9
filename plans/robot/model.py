"""Kinematic and static model of the KUKA LBR iiwa 14 R820: FK, Jacobian, manipulability, gravity.

Reads the URDF shipped with ``pybullet_data`` (only its file path; PyBullet itself is never
imported here) and replaces the URDF's placeholder limits with the datasheet values.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dpotrf as _dpotrf
from scipy.linalg.lapack import dpotrs as _dpotrs

from plans.errors import LayupError
from plans.robot.se3 import translation

N_JOINTS = 7

# Datasheet values of the LBR iiwa 14 R820 (the URDF holds 10 rad/s and 300 N m for every joint).
IIWA14_Q_MAX_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)
IIWA14_QD_MAX_DEG_S = (85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0)
IIWA14_TAU_MAX_NM = (320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0)

# The URDF ends at the link-7 frame, 81 mm past axis 6; the mounting flange of the iiwa 14 sits
# 126 mm past axis 6 (datasheet), i.e. 45 mm further along link 7's z axis.
T_LINK7_FLANGE = translation(0.0, 0.0, 0.045)

_MAX_TCP_FRAMES = 64
LINK_NAMES = tuple(f"lbr_iiwa_link_{i}" for i in range(N_JOINTS + 1))


def default_urdf_path() -> str:
    """Return the path of ``kuka_iiwa/model.urdf`` inside the installed ``pybullet_data``."""
    import pybullet_data  # a data-only package: importing it does not load PyBullet

    return os.path.join(pybullet_data.getDataPath(), "kuka_iiwa", "model.urdf")


def _vec7(name: str, value: np.ndarray | tuple[float, ...]) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (N_JOINTS,) or not np.all(np.isfinite(arr)):
        raise LayupError(f"{name} must hold {N_JOINTS} finite values, got {value!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of a 7-joint arm, SI units, each an array of shape (7,).

    Attributes:
        q_min: lower joint position limits (rad).
        q_max: upper joint position limits (rad).
        qd_max: maximum joint speed magnitudes (rad/s), > 0.
        tau_max: maximum joint torque magnitudes (N m), > 0.
    """

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    tau_max: np.ndarray

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "qd_max", "tau_max"):
            object.__setattr__(self, name, _vec7(name, getattr(self, name)))
        if np.any(self.q_min >= self.q_max):
            raise LayupError(f"q_min must be below q_max, got {self.q_min} and {self.q_max}")
        if np.any(self.qd_max <= 0.0) or np.any(self.tau_max <= 0.0):
            raise LayupError("qd_max and tau_max must be positive")

    @classmethod
    def iiwa14(cls) -> JointLimits:
        """Return the datasheet limits of the LBR iiwa 14 R820."""
        q = np.deg2rad(IIWA14_Q_MAX_DEG)
        return cls(-q, q, np.deg2rad(IIWA14_QD_MAX_DEG_S), np.array(IIWA14_TAU_MAX_NM))

    def contains(self, q: np.ndarray, tol: float = 0.0) -> bool:
        """Return whether ``q`` (7,) lies within the position limits, widened by ``tol`` (rad)."""
        return bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))


@dataclass(frozen=True)
class Payload:
    """A rigid tool on the flange, for gravity torques.

    Attributes:
        mass_kg: tool mass (kg), >= 0.
        com_flange: centre of mass in the flange frame (m), shape (3,).
    """

    mass_kg: float
    com_flange: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        com = np.array(self.com_flange, dtype=float).reshape(-1)
        if com.shape != (3,) or not np.all(np.isfinite(com)):
            raise LayupError(f"payload com_flange must be 3 finite values, got {self.com_flange!r}")
        if not np.isfinite(self.mass_kg) or self.mass_kg < 0.0:
            raise LayupError(f"payload mass must be >= 0 kg, got {self.mass_kg}")
        com.setflags(write=False)
        object.__setattr__(self, "com_flange", com)


def manipulability(J: np.ndarray) -> np.ndarray:
    """Return Yoshikawa's index sqrt(det(J J^T)) of a Jacobian (6, 7) or a stack (..., 6, 7)."""
    JJt = J @ np.swapaxes(J, -1, -2)
    return np.sqrt(np.maximum(np.linalg.det(JJt), 0.0))


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along the last axis; much faster than ``np.cross`` on small arrays."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


_I_IDX, _K_IDX = np.meshgrid(np.arange(N_JOINTS), np.arange(N_JOINTS), indexing="ij")
_LOWER_OR_DIAG = (_I_IDX <= _K_IDX)[:, None, :]  # (i, 1, k)
_STRICT_UPPER = (_I_IDX < _K_IDX)[:, None, :]


def jacobian_derivatives(J: np.ndarray) -> np.ndarray:
    """Return dJ/dq_i for every joint i, shape (7, 6, 7), of a point Jacobian of a revolute chain.

    ``J`` must be a world-aligned point Jacobian (rows v then omega, see
    :meth:`Iiwa14.jacobian`) of a point fixed to the last link of a serial chain of 7 revolute
    joints. Its columns already hold the joint axes ``z_k`` and ``z_k x (p - o_k)``, which is all
    the second derivative needs: for i <= k, dJv_k/dq_i = z_i x Jv_k and dJw_k/dq_i = z_i x z_k;
    for i > k, dJv_k/dq_i = z_k x Jv_i and dJw_k/dq_i = 0.
    """
    wx, wy, wz = J[3], J[4], J[5]
    S = np.zeros((N_JOINTS, 3, 3))  # S[i] = skew(z_i)
    S[:, 0, 1] = -wz
    S[:, 0, 2] = wy
    S[:, 1, 0] = wz
    S[:, 1, 2] = -wx
    S[:, 2, 0] = -wy
    S[:, 2, 1] = wx
    A = S @ J[:3]  # A[i, :, k] = z_i x Jv_k
    out = np.empty((N_JOINTS, 6, N_JOINTS))
    out[:, :3, :] = np.where(_LOWER_OR_DIAG, A, A.transpose(2, 1, 0))
    out[:, 3:, :] = (S @ J[3:]) * _STRICT_UPPER
    return out


def manipulability_single(J: np.ndarray) -> float:
    """Return sqrt(det(J J^T)) of one Jacobian (6, 7) via Cholesky (0 when rank deficient)."""
    c, info = _dpotrf(J @ J.T)
    if info != 0:
        return 0.0
    return math.prod(c.diagonal().tolist())


def manipulability_gradient(J: np.ndarray, dJ: np.ndarray) -> tuple[float, np.ndarray]:
    """Return the manipulability and its gradient (7,) given J (6, 7) and dJ/dq (7, 6, 7).

    One Cholesky factorisation of ``J J^T`` gives both: the determinant is the squared
    product of its diagonal, and it solves for ``(J J^T)^-1 J``. LAPACK directly and a
    matrix-vector product instead of ``det``, ``solve`` and ``einsum``: 15 us, not 67 (the
    singularity penalty's gradient runs in the constrained IK's inner loop).
    """
    c, info = _dpotrf(J @ J.T)
    if info != 0:
        return 0.0, np.zeros(J.shape[1])
    sigma = math.prod(c.diagonal().tolist())
    if sigma <= 0.0:
        return 0.0, np.zeros(J.shape[1])
    # d sigma = sigma * tr((J J^T)^-1 dJ J^T)
    A, _ = _dpotrs(c, J)  # (6, 7) = (J J^T)^-1 J
    n = dJ.shape[0]
    return sigma, sigma * (dJ.reshape(n, -1) @ A.reshape(-1))


class Iiwa14:
    """The LBR iiwa 14 R820 with datasheet limits, an optional tool payload and fast kinematics.

    Frames: ``base`` is the URDF root ``lbr_iiwa_link_0`` (z up through axis 1); ``flange`` is
    the mounting flange 45 mm past the URDF's link-7 frame. Jacobians are 6x7 with rows
    ``(v, omega)``: ``v`` the linear velocity of the reference point (flange origin or TCP) and
    ``omega`` the angular velocity, both expressed in the base frame (pinocchio's
    ``LOCAL_WORLD_ALIGNED``). Single-configuration calls go through pinocchio; batched FK is
    vectorised numpy over the same joint placements.

    A model owns one pinocchio ``Data``: use one instance per thread.
    """

    def __init__(
        self,
        limits: JointLimits | None = None,
        payload: Payload | None = None,
        urdf_path: str | None = None,
    ) -> None:
        path = urdf_path or default_urdf_path()
        if not os.path.isfile(path):
            raise LayupError(f"robot URDF not found: {path}")
        self.urdf_path = path
        self.limits = limits or JointLimits.iiwa14()
        self.payload = payload
        self.T_link7_flange = T_LINK7_FLANGE.copy()
        model = self._fresh_model()
        self._model = model
        self._data = model.createData()
        self._tcp_frames: dict[bytes, int] = {}
        placements = [model.jointPlacements[j] for j in range(1, model.njoints)]
        self._R_place = np.array([M.rotation for M in placements])  # (7, 3, 3)
        self._p_place = np.array([M.translation for M in placements])  # (7, 3)

    def _fresh_model(self) -> pin.Model:
        path = self.urdf_path
        model = pin.buildModelFromUrdf(path)
        if model.nq != N_JOINTS or model.nv != N_JOINTS:
            raise LayupError(f"expected a {N_JOINTS}-joint arm in {path}, got nq={model.nq}")
        for j in range(1, model.njoints):
            if model.joints[j].shortname() != "JointModelRZ":
                raise LayupError(f"joint {model.names[j]} is not revolute about z; unsupported")
        payload = self.payload
        if payload is not None and payload.mass_kg > 0.0:
            T = self.T_link7_flange
            com_link7 = T[:3, :3] @ payload.com_flange + T[:3, 3]
            # A point mass is enough for static torques; the tool's own inertia never enters.
            tool = pin.Inertia(payload.mass_kg, com_link7, np.zeros((3, 3)))
            model.inertias[N_JOINTS] = model.inertias[N_JOINTS] + tool
        return model

    @property
    def pinocchio_model(self) -> pin.Model:
        """The underlying pinocchio model (link-7 inertia includes the payload)."""
        return self._model

    # -- single configuration (pinocchio) ------------------------------------------------

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Return ``T_base_flange`` (4, 4) at joint positions ``q`` (7,) (rad)."""
        pin.forwardKinematics(self._model, self._data, np.asarray(q, dtype=float))
        return self._data.oMi[N_JOINTS].homogeneous @ self.T_link7_flange

    def fk_links(self, q: np.ndarray) -> np.ndarray:
        """Return the link frames ``T_base_link_i`` for links 0..7, shape (8, 4, 4)."""
        pin.forwardKinematics(self._model, self._data, np.asarray(q, dtype=float))
        return np.array([self._data.oMi[j].homogeneous for j in range(N_JOINTS + 1)])

    def kinematics(
        self, q: np.ndarray, T_flange_tcp: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(T_base_tcp, J_tcp)`` in one pass: the TCP pose (4, 4) and Jacobian (6, 7).

        Without ``T_flange_tcp`` the TCP is the flange.
        """
        fid = self._frame_id(T_flange_tcp)  # may rebuild data: fetch data after it
        model, data = self._model, self._data
        J = pin.computeFrameJacobian(
            model, data, np.asarray(q, dtype=float), fid, pin.LOCAL_WORLD_ALIGNED
        )
        return pin.updateFramePlacement(model, data, fid).homogeneous, J

    def kinematics_se3(
        self, q: np.ndarray, T_flange_tcp: np.ndarray | None = None
    ) -> tuple[pin.SE3, np.ndarray]:
        """Like :meth:`kinematics`, but the pose as a pinocchio ``SE3`` (for SE(3) solvers)."""
        fid = self._frame_id(T_flange_tcp)
        model, data = self._model, self._data
        J = pin.computeFrameJacobian(
            model, data, np.asarray(q, dtype=float), fid, pin.LOCAL_WORLD_ALIGNED
        )
        return pin.updateFramePlacement(model, data, fid), J

    def kinematics_local(
        self, q: np.ndarray, T_flange_tcp: np.ndarray | None = None
    ) -> tuple[pin.SE3, np.ndarray]:
        """Return the TCP pose (``SE3``) and the Jacobian in the TCP frame (pinocchio ``LOCAL``).

        Rows are the TCP's linear and angular velocity expressed in the TCP frame.
        """
        fid = self._frame_id(T_flange_tcp)
        model, data = self._model, self._data
        q = np.asarray(q, dtype=float)
        pin.forwardKinematics(model, data, q)
        J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
        return pin.updateFramePlacement(model, data, fid), J

    def _frame_id(self, T_flange_tcp: np.ndarray | None) -> int:
        # One pinocchio frame per distinct TCP keeps the per-call cost in C++; a tool has a
        # handful of TCPs, so the cache stays small.
        key = b"" if T_flange_tcp is None else np.asarray(T_flange_tcp, dtype=float).tobytes()
        fid = self._tcp_frames.get(key)
        if fid is None:
            if len(self._tcp_frames) >= _MAX_TCP_FRAMES:
                # Many distinct TCPs (e.g. one per waypoint): start the cache over rather than
                # let the model grow without bound.
                self._model = self._fresh_model()
                self._tcp_frames.clear()
            T = self.T_link7_flange if T_flange_tcp is None else self.T_link7_flange @ T_flange_tcp
            if not np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9):
                raise LayupError("T_flange_tcp must be a rigid transform (orthonormal rotation)")
            frame = pin.Frame(
                f"tcp_{len(self._tcp_frames)}",
                N_JOINTS,
                self._model.getFrameId(LINK_NAMES[-1]),
                pin.SE3(T[:3, :3], T[:3, 3]),
                pin.FrameType.OP_FRAME,
            )
            fid = self._model.addFrame(frame, False)
            self._data = self._model.createData()
            self._tcp_frames[key] = fid
        return fid

    def jacobian(self, q: np.ndarray, T_flange_tcp: np.ndarray | None = None) -> np.ndarray:
        """Return the 6x7 Jacobian of the TCP (or flange), rows (v, omega) in the base frame."""
        return self.kinematics(q, T_flange_tcp)[1]

    def manipulability(self, q: np.ndarray, T_flange_tcp: np.ndarray | None = None) -> float:
        """Return sqrt(det(J J^T)) at ``q`` for the TCP (or flange) Jacobian."""
        return manipulability_single(self.jacobian(q, T_flange_tcp))

    def gravity_torques(self, q: np.ndarray) -> np.ndarray:
        """Return the joint torques (N m, (7,)) that hold the arm and payload still at ``q``."""
        return pin.computeGeneralizedGravity(
            self._model, self._data, np.asarray(q, dtype=float)
        ).copy()

    def gravity_torques_derivative(self, q: np.ndarray) -> np.ndarray:
        """Return d(gravity torques)/dq, shape (7, 7) (N m / rad), analytic (pinocchio)."""
        return pin.computeGeneralizedGravityDerivatives(
            self._model, self._data, np.asarray(q, dtype=float)
        ).copy()

    # -- many configurations (numpy) -----------------------------------------------------

    def fk_links_batch(self, Q: np.ndarray) -> np.ndarray:
        """Return ``T_base_link_i`` for links 0..7 at every row of ``Q`` (n, 7): (n, 8, 4, 4)."""
        R, p = self._chain_batch(np.atleast_2d(np.asarray(Q, dtype=float)), keep_all=True)
        n = R.shape[0]
        T = np.zeros((n, N_JOINTS + 1, 4, 4))
        T[..., :3, :3] = R
        T[..., :3, 3] = p
        T[..., 3, 3] = 1.0
        return T

    def fk_batch(self, Q: np.ndarray, T_flange_tcp: np.ndarray | None = None) -> np.ndarray:
        """Return ``T_base_flange`` (or the TCP) at every row of ``Q`` (n, 7): shape (n, 4, 4)."""
        R7, p7 = self._chain_batch(np.atleast_2d(np.asarray(Q, dtype=float)), keep_all=False)
        T_link7_tcp = (
            self.T_link7_flange if T_flange_tcp is None else self.T_link7_flange @ T_flange_tcp
        )
        n = R7.shape[0]
        T = np.zeros((n, 4, 4))
        T[:, :3, :3] = R7 @ T_link7_tcp[:3, :3]
        T[:, :3, 3] = p7 + R7 @ T_link7_tcp[:3, 3]
        T[:, 3, 3] = 1.0
        return T

    def _chain_batch(
        self, Q: np.ndarray, keep_all: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """Chain the joint transforms for every row of Q; returns (R (n[, 8], 3, 3), p)."""
        if Q.ndim != 2 or Q.shape[1] != N_JOINTS:
            raise LayupError(f"joint batch must have shape (n, {N_JOINTS}), got {Q.shape}")
        n = Q.shape[0]
        # Structure of arrays: every entry of R and p is one contiguous length-n vector, so
        # each step is a few dozen vector operations instead of n small matrix products.
        c, s = np.cos(Q.T), np.sin(Q.T)
        one, zero = np.ones(n), np.zeros(n)
        R = [[one, zero, zero], [zero, one, zero], [zero, zero, one]]
        p = [zero, zero, zero]
        if keep_all:
            R_all = np.empty((n, N_JOINTS + 1, 3, 3))
            p_all = np.empty((n, N_JOINTS + 1, 3))
            R_all[:, 0] = np.eye(3)
            p_all[:, 0] = 0.0
        for j in range(N_JOINTS):
            Rp, pp = self._R_place[j], self._p_place[j]
            p = [p[i] + _lin(R[i], pp) for i in range(3)]
            A = [[_lin(R[i], Rp[:, k]) for k in range(3)] for i in range(3)]
            cj, sj = c[j], s[j]
            R = [[cj * a[0] + sj * a[1], cj * a[1] - sj * a[0], a[2]] for a in A]
            if keep_all:
                R_all[:, j + 1] = np.array(R).transpose(2, 0, 1)
                p_all[:, j + 1] = np.array(p).T
        if keep_all:
            return R_all, p_all
        return np.array(R).transpose(2, 0, 1), np.array(p).T

    def random_configurations(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Return ``n`` joint vectors drawn uniformly within the position limits, (n, 7)."""
        return rng.uniform(self.limits.q_min, self.limits.q_max, size=(n, N_JOINTS))


def _lin(row: list[np.ndarray], w: np.ndarray) -> np.ndarray:
    """Return sum_k row[k] * w[k] over length-n vectors, skipping exact zeros of ``w``."""
    out = None
    for k in range(3):
        if w[k] != 0.0:
            term = row[k] * w[k]
            out = term if out is None else out + term
    return np.zeros_like(row[0]) if out is None else out


