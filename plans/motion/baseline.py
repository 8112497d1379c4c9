"""The naive timing a planned cell is compared with: constant TCP speed, a trapezoid a segment.

Every drape stroke is rolled segment by segment between its waypoints, each a trapezoid from
rest to rest at the roller speed; every other move goes along the same joint path with its
TCP at a constant :data:`FREE_TCP_SPEED_MPS` (a trapezoid over the TCP's path length). Neither
is faster than a synchronised joint-space trapezoid at the joint limits allows. The gripper's
times and the schedule's order (grasping robots, then draping robot, per stage) are the same.
"""

from __future__ import annotations

import numpy as np

from plans.motion.limits import MotionLimits
from plans.motion.schedule import MotionPlan

#: Tangential acceleration of the roller in the baseline's segment trapezoids (m/s^2).
TCP_ACCELERATION_MPS2 = 0.5
#: TCP speed of the baseline's moves off the surface (m/s): the reduced speed of 250 mm/s
#: commonly set for a robot working beside people.
FREE_TCP_SPEED_MPS = 0.25


def trapezoid_s(distance: float, v_max: float, a_max: float) -> float:
    """Time (s) to cover ``distance`` from rest to rest at speed <= v_max, accel <= a_max."""
    if distance <= 0.0:
        return 0.0
    if distance >= v_max * v_max / a_max:
        return distance / v_max + v_max / a_max
    return 2.0 * float(np.sqrt(distance / a_max))


def joint_trapezoid_s(q0: np.ndarray, q1: np.ndarray, limits: MotionLimits) -> float:
    """Time (s) of a synchronised joint-space trapezoid: the slowest joint's."""
    d = np.abs(np.asarray(q1, float) - np.asarray(q0, float))
    return max(trapezoid_s(float(dj), float(v), float(a))
               for dj, v, a in zip(d, limits.qd_max, limits.qdd_max, strict=True))  # fmt: skip


def stroke_baseline_s(stroke, limits: MotionLimits, speed_mps: float) -> float:
    """A stroke rolled segment by segment, each a trapezoid from rest to rest."""
    ds = np.diff(stroke.s_m)
    dq = np.abs(np.diff(stroke.q, axis=0))
    total = 0.0
    for L, d in zip(ds, dq, strict=True):
        # The roller speed no joint exceeds its limit at: q moves by d over L.
        v = min(speed_mps, float(np.min(limits.qd_max * L / np.maximum(d, 1e-12))))
        total += max(trapezoid_s(float(L), v, TCP_ACCELERATION_MPS2),
                     joint_trapezoid_s(np.zeros(7), d, limits))  # fmt: skip
    return total


def leg_baseline_s(piece, plan: MotionPlan, robot: str) -> float:
    """A leg's joint path with the TCP at a constant speed (a trapezoid over its length)."""
    from plans.robot.model import Iiwa14

    tool = plan.tools[robot]
    f = np.linspace(0.0, 1.0, 41)[:, None]
    Q = piece.q0 + f * (piece.q1 - piece.q0)
    p = Iiwa14().fk_batch(Q, tool.T_flange_tcp)[:, :3, 3]
    length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    return max(trapezoid_s(length, FREE_TCP_SPEED_MPS, TCP_ACCELERATION_MPS2),
               joint_trapezoid_s(piece.q0, piece.q1, plan.limits))  # fmt: skip


def baseline_cycle_s(plan: MotionPlan) -> float:
    """The cycle time of the same schedule with every motion timed by the baseline (s)."""
    per_stage: dict[int, dict[str, float]] = {}
    for name, tl in plan.timelines.items():
        for _, stage, p in tl.pieces:
            if p.kind == "stroke":
                dt = stroke_baseline_s(p.stroke.stroke, plan.limits, plan.speed_cap_mps)
            elif p.kind == "leg":
                dt = leg_baseline_s(p, plan, name)
            elif p.action in ("wait", "hold"):
                dt = 0.0  # waiting for the others: the schedule below adds it back
            else:
                dt = p.duration_s  # the gripper's own times
            d = per_stage.setdefault(stage, {"drape": 0.0, "grasp1": 0.0, "grasp2": 0.0})
            d[name] += dt
    # Per stage the grasping robots act together, then the draping robot rolls.
    return float(sum(max(d["grasp1"], d["grasp2"]) + d["drape"] for d in per_stage.values()))
