"""Joint limits that timed motions respect: range and speed from the datasheet, acceleration, jerk.

KUKA publishes no joint acceleration or jerk limits for the LBR iiwa 14; the defaults here are
a stated choice (full speed in 0.4 s, full acceleration in 0.1 s), recorded in the plan bundle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plans.errors import LayupError
from plans.robot.model import JointLimits, _vec7

#: Time to reach the datasheet speed at the default acceleration limit (s).
RAMP_TO_SPEED_S = 0.4
#: Time to reach the default acceleration limit at the default jerk limit (s).
RAMP_TO_ACCELERATION_S = 0.1


@dataclass(frozen=True)
class MotionLimits:
    """What every sample of a planned motion must stay within, SI units, each (7,).

    Attributes:
        q_min: lower joint positions (rad).
        q_max: upper joint positions (rad).
        qd_max: joint speed magnitudes (rad/s).
        qdd_max: joint acceleration magnitudes (rad/s^2).
        qddd_max: joint jerk magnitudes (rad/s^3), for the Ruckig legs.
    """

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray
    qddd_max: np.ndarray

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "qd_max", "qdd_max", "qddd_max"):
            object.__setattr__(self, name, _vec7(name, getattr(self, name)))
        if np.any(self.q_min >= self.q_max):
            raise LayupError("joint limits: q_min must lie below q_max for every joint")
        for name in ("qd_max", "qdd_max", "qddd_max"):
            if np.any(getattr(self, name) <= 0.0):
                raise LayupError(f"joint limits: {name} must be positive")

    @classmethod
    def iiwa14(cls, joint: JointLimits | None = None) -> MotionLimits:
        """The iiwa's datasheet range and speeds with the default acceleration and jerk."""
        j = joint or JointLimits.iiwa14()
        acc = j.qd_max / RAMP_TO_SPEED_S
        return cls(j.q_min, j.q_max, j.qd_max, acc, acc / RAMP_TO_ACCELERATION_S)

    def scaled(self, speed: float = 1.0, acceleration: float = 1.0) -> MotionLimits:
        """The same range with speed and acceleration (and jerk with it) scaled down."""
        if not (0.0 < speed <= 1.0 and 0.0 < acceleration <= 1.0):
            raise LayupError("limit scales must lie in (0, 1]")
        return MotionLimits(
            self.q_min,
            self.q_max,
            self.qd_max * speed,
            self.qdd_max * acceleration,
            self.qddd_max * acceleration,
        )

    def to_json(self) -> dict:
        """The bundle's ``limits``: seven numbers each."""
        return {
            "q_min_rad": [round(float(v), 9) for v in self.q_min],
            "q_max_rad": [round(float(v), 9) for v in self.q_max],
            "max_speed_rad_s": [round(float(v), 9) for v in self.qd_max],
            "max_acc_rad_s2": [round(float(v), 9) for v in self.qdd_max],
            "max_jerk_rad_s3": [round(float(v), 9) for v in self.qddd_max],
        }

    @classmethod
    def from_json(cls, d: dict) -> MotionLimits:
        """Inverse of :meth:`to_json`."""
        try:
            return cls(
                d["q_min_rad"], d["q_max_rad"], d["max_speed_rad_s"], d["max_acc_rad_s2"],
                d["max_jerk_rad_s3"],
            )  # fmt: skip
        except KeyError as exc:
            raise LayupError(f"limits: missing {exc}") from None
