"""The pieces a robot's timeline is made of: Ruckig legs, TOPP-RA strokes and dwells.

Every piece starts and ends at rest, so pieces join without a jump in speed, and each can be
evaluated at any time of its own (position, speed, acceleration). Ruckig's community version
plans state to state only, so a multi-point motion is several legs in a row.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

from plans.errors import InfeasibleError
from plans.motion.limits import MotionLimits
from plans.robot.model import N_JOINTS

#: Shares of the limits the Ruckig legs are planned with: Ruckig keeps its limits exactly, and
#: the shares leave the cubic interpolation of the knots room within the stated limits.
LEG_SPEED_SHARE = 0.98
LEG_ACCELERATION_SHARE = 0.95
LEG_JERK_SHARE = 0.99


@dataclass(frozen=True)
class Piece:
    """One piece of a robot's timeline, from rest to rest.

    Attributes:
        action: what the robot does in it (``roll``, ``transit``, ``regrasp``, ``reposition``,
            ``hold``, ``release``, ``wait``, ``grasp``).
        kind: ``leg`` (Ruckig), ``stroke`` (TOPP-RA) or ``dwell`` (standing still).
        duration_s: its duration (s), > 0 except for an empty dwell.
        q0: configuration at its start (7,).
        q1: configuration at its end (7,).
        stroke: for a stroke, the :class:`plans.motion.stroke.TimedStroke`.
        label: what it is, for messages (``stroke 12``, ``lift after stroke 3``).
    """

    action: str
    kind: str
    duration_s: float
    q0: np.ndarray
    q1: np.ndarray
    stroke: object | None = None
    label: str = ""
    _traj: Trajectory | None = field(default=None, repr=False, compare=False)

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, qd, qdd)`` at times ``t`` (m,) from the piece's start, each (m, 7)."""
        t = np.clip(np.asarray(t, float).reshape(-1), 0.0, self.duration_s)
        if self.kind == "dwell":
            z = np.zeros((len(t), N_JOINTS))
            return np.tile(self.q0, (len(t), 1)), z, z.copy()
        if self.kind == "stroke":
            return self.stroke.at(t)
        q, qd, qdd = (np.empty((len(t), N_JOINTS)) for _ in range(3))
        for i, ti in enumerate(t):
            q[i], qd[i], qdd[i] = self._traj.at_time(float(ti))
        return q, qd, qdd

    def switch_times(self) -> np.ndarray:
        """Times (from the start) where its highest derivative switches.

        A stroke's grid points, a Ruckig leg's phase boundaries; none for a dwell.
        """
        if self.kind == "stroke":
            return np.asarray(self.stroke.knot_times(), float)
        if self.kind == "leg":
            edges = [np.cumsum(prof.t) for prof in self._traj.profiles[0]]
            return np.unique(np.concatenate(edges))
        return np.zeros(0)

    def jerk(self, t: np.ndarray) -> np.ndarray:
        """Joint jerk (m, 7) of a Ruckig leg at times ``t``, from its profile's phases."""
        t = np.clip(np.asarray(t, float).reshape(-1), 0.0, self.duration_s)
        out = np.zeros((len(t), N_JOINTS))
        if self.kind != "leg":
            raise ValueError("jerk is defined here for Ruckig legs only")
        for j, prof in enumerate(self._traj.profiles[0]):
            edges = np.concatenate([[0.0], np.cumsum(prof.t)])
            k = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(prof.j) - 1)
            out[:, j] = np.asarray(prof.j)[k]
        return out


def dwell(q: np.ndarray, duration_s: float, action: str, label: str = "") -> Piece:
    """Standing still at ``q`` for ``duration_s``."""
    q = np.asarray(q, float).copy()
    return Piece(action, "dwell", max(0.0, float(duration_s)), q, q, label=label)


def leg(
    q0: np.ndarray,
    q1: np.ndarray,
    limits: MotionLimits,
    action: str,
    label: str = "",
    min_duration_s: float = 0.0,
) -> Piece:
    """A jerk-limited, time-optimal motion from rest at ``q0`` to rest at ``q1`` (Ruckig).

    Phase synchronisation makes every joint follow the same profile shape, so the leg is a
    straight line in joint space: what the collision checks sample is the whole path.
    ``min_duration_s`` stretches a leg that must go slower (a ply carried along).

    Raises:
        InfeasibleError: Ruckig finds no trajectory (names the leg and Ruckig's result).
    """
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    if np.allclose(q0, q1, atol=1e-12, rtol=0.0):
        return dwell(q0, min_duration_s, action, label)
    otg = Ruckig(N_JOINTS)
    inp = InputParameter(N_JOINTS)
    inp.current_position = q0.tolist()
    inp.current_velocity = [0.0] * N_JOINTS
    inp.current_acceleration = [0.0] * N_JOINTS
    inp.target_position = q1.tolist()
    inp.target_velocity = [0.0] * N_JOINTS
    inp.target_acceleration = [0.0] * N_JOINTS
    inp.max_velocity = (limits.qd_max * LEG_SPEED_SHARE).tolist()
    inp.max_acceleration = (limits.qdd_max * LEG_ACCELERATION_SHARE).tolist()
    inp.max_jerk = (limits.qddd_max * LEG_JERK_SHARE).tolist()
    inp.synchronization = Synchronization.Phase
    if min_duration_s > 0.0:
        inp.minimum_duration = float(min_duration_s)
    traj = Trajectory(N_JOINTS)
    res = otg.calculate(inp, traj)
    if res not in (Result.Working, Result.Finished):
        raise InfeasibleError(f"{label or action}: Ruckig finds no trajectory ({res})")
    return Piece(action, "leg", float(traj.duration), q0.copy(), q1.copy(), label=label,
                 _traj=traj)  # fmt: skip
