"""Value types of robot placement: a base pose on the floor and what evaluating it found.

Frozen dataclasses in SI units; they validate themselves and hold no algorithm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plans.errors import LayupError


@dataclass(frozen=True)
class Placement:
    """A robot base standing on the floor or table: ``T_mold_robot`` from (x, y, yaw, z).

    Poses are in the mold frame (mold at the origin, z up, table top at z = 0); where the
    mold stands in a real cell (``T_world_mold``) is registration's business.

    Attributes:
        x_m: base position along the mold frame's x (m).
        y_m: base position along the mold frame's y (m).
        yaw_rad: rotation of the base about the mold frame's z (rad), wrapped to [-pi, pi).
        z_m: base height (m); 0 puts the base on the table top.
    """

    x_m: float
    y_m: float
    yaw_rad: float
    z_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "yaw_rad", "z_m"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise LayupError(f"placement {name} must be finite, got {v}")
            object.__setattr__(self, name, v)
        wrapped = (self.yaw_rad + math.pi) % (2.0 * math.pi) - math.pi
        object.__setattr__(self, "yaw_rad", wrapped)

    @property
    def T_mold_robot(self) -> np.ndarray:
        """The base pose in the mold frame (4, 4)."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = (self.x_m, self.y_m, self.z_m)
        return T

    @property
    def T_robot_mold(self) -> np.ndarray:
        """The mold frame in the base frame (4, 4): maps mold points into base coordinates."""
        T = self.T_mold_robot
        out = np.eye(4)
        out[:3, :3] = T[:3, :3].T
        out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
        return out

    @property
    def xy(self) -> np.ndarray:
        """Base position in the floor plane (2,) (m)."""
        return np.array([self.x_m, self.y_m])

    def as_vector(self) -> np.ndarray:
        """(x, y, yaw, z) as an array (4,)."""
        return np.array([self.x_m, self.y_m, self.yaw_rad, self.z_m])

    @classmethod
    def from_vector(cls, v: np.ndarray) -> Placement:
        """Inverse of :meth:`as_vector`."""
        return cls(float(v[0]), float(v[1]), float(v[2]), float(v[3]))

    def to_json(self) -> dict:
        """Metres and degrees, for files and the CLI."""
        return {
            "x_m": round(self.x_m, 6),
            "y_m": round(self.y_m, 6),
            "yaw_deg": round(math.degrees(self.yaw_rad), 4),
            "z_m": round(self.z_m, 6),
        }


@dataclass(frozen=True)
class Failure:
    """One waypoint that the exact evaluation could not solve.

    Attributes:
        path: index of the path (drape path, or grasp location group) it belongs to.
        waypoint: index of the waypoint within that path.
        constraint: value of the failed :class:`plans.robot.ik.Constraint`.
        detail: the IK's description of the violation.
        amount: how far the constraint misses its bound, in its own measure.
    """

    path: int
    waypoint: int
    constraint: str
    detail: str
    amount: float = 0.0

    def __str__(self) -> str:
        return f"path {self.path} waypoint {self.waypoint}: {self.constraint} ({self.detail})"


@dataclass(frozen=True)
class Evaluation:
    """Outcome of the exact (layer 2) evaluation of one placement.

    Attributes:
        placement: the evaluated base pose.
        verified: every waypoint was solved under every constraint.
        solved: number of waypoints solved.
        waypoints: number of waypoints of the task.
        failures: waypoints that failed (at most the evaluation's failure budget).
        q: joint paths, one (n_k, 7) array per path (NaN rows where unsolved or unattempted).
        min_manipulability: smallest manipulability over solved waypoints.
        max_joint_speed_ratio: largest |qdot| / qdot_max over solved waypoints (instantaneous
            velocity J^+ v of the process speed, and the transition from the previous one).
        max_torque_ratio: largest |tau| / tau_max over solved waypoints (gravity and force).
        time_s: wall time of the evaluation (s).
        variants: per path, 0 if solved with the task's frames and TCPs, 1 with its
            alternatives (roller turned half a turn), 2 with TCPs assigned for this placement,
            3 with TCPs assigned for this placement on the alternative frames.
        T_flange_tcp: per path, the TCP used at each waypoint, (n_k, 4, 4) (empty tuple if
            not recorded).
    """

    placement: Placement
    verified: bool
    solved: int
    waypoints: int
    failures: tuple[Failure, ...]
    q: tuple[np.ndarray, ...]
    min_manipulability: float
    max_joint_speed_ratio: float
    max_torque_ratio: float
    time_s: float
    variants: tuple[int, ...] = ()
    T_flange_tcp: tuple[np.ndarray, ...] = ()

    def __post_init__(self) -> None:
        if self.verified and (self.failures or self.solved != self.waypoints):
            raise LayupError("a verified evaluation solves every waypoint and has no failures")

    def summary(self) -> dict:
        """JSON-friendly figures (m, degrees, ratios)."""
        return self.placement.to_json() | {
            "waypoints": self.waypoints,
            "solved": self.solved,
            "verified": self.verified,
            "min_manipulability": round(self.min_manipulability, 6),
            "max_joint_speed_ratio": round(self.max_joint_speed_ratio, 6),
            "max_torque_ratio": round(self.max_torque_ratio, 6),
            "failures": [str(f) for f in self.failures],
        }
