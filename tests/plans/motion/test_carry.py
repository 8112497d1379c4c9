"""A held ply's carry: straight in joint space when clear, else along the gripper's line."""

import numpy as np
import pytest

from plans.errors import InfeasibleError
from plans.motion.limits import MotionLimits
from plans.motion.schedule import CARRY_STEP_M, Timeline, _carry, _Way
from plans.robot.ik import ConstrainedIk, IkSettings, IkTarget
from plans.robot.model import Iiwa14

T_TCP = np.eye(4)


class _WallArm:
    """The motion planner's arm interface on the real kinematics and IK, one obstacle: a wall.

    The TCP must keep out of the half-space ``x > wall_x``; IK is the placement's solver
    without spheres, so only the wall decides what is clear.
    """

    def __init__(self, wall_x: float) -> None:
        self.name, self.robot, self.wall_x = "grasp1", Iiwa14(), wall_x
        self.ik = ConstrainedIk(self.robot, IkSettings())

    def tcp_pose(self, q, T_flange_tcp):
        return self.robot.fk(q) @ T_flange_tcp

    def solve(self, T, T_flange_tcp, q_guess, what, cone_rad=None):
        r = self.ik.solve(IkTarget(T, T_flange_tcp, cone_rad), q_guess)
        if not r.success:
            raise InfeasibleError(f"no configuration for {what}")
        return r.q

    def _clear(self, Q):
        return np.array([self.wall_x - self.robot.fk(q)[0, 3] for q in Q])

    def line_clear(self, q0, q1, obstacles=None, off_surface=False):
        c = self._clear(q0 + np.linspace(0, 1, 41)[:, None] * (q1 - q0))
        return bool(c.min() >= 0.0), float(c.min())

    def line_blocker(self, q0, q1, obstacles=None, off_surface=False):
        return "the wall"


def _ends(robot):
    """Two configurations whose TCPs are 0.2 m apart, the joint-space line between them swinging
    the TCP outwards (joint 1 turns 1.2 rad while the elbow folds and unfolds)."""
    q_a = np.array([-0.6, 0.6, 0.0, -1.6, 0.0, 0.9, 0.0])
    q_b = np.array([0.6, 0.6, 0.0, -1.6, 0.0, 0.9, 0.0])
    return q_a, q_b


def test_a_carry_blocked_in_joint_space_follows_the_grippers_straight_line():
    robot = Iiwa14()
    q_a, q_b = _ends(robot)
    p_a, p_b = robot.fk(q_a)[:3, 3], robot.fk(q_b)[:3, 3]
    mid = robot.fk(0.5 * (q_a + q_b))[0, 3]  # the joint line's TCP bulges to larger x
    assert mid > max(p_a[0], p_b[0]) + 0.02
    arm = _WallArm(wall_x=max(p_a[0], p_b[0]) + 0.01)
    assert not arm.line_clear(q_a, q_b)[0]
    tl = Timeline("grasp1", q_a)
    q_end = _carry(arm, tl, 2, q_a, q_b, T_TCP, MotionLimits.iiwa14(), _Way(None, 0.0, None))
    assert np.allclose(robot.fk(q_end)[:3, 3], p_b, atol=1e-4)
    legs = [p for _, _, p in tl.pieces]
    assert len(legs) >= np.linalg.norm(p_b - p_a) / CARRY_STEP_M
    # Each leg starts where the last ended and its TCP stays on the line, short of the wall.
    for leg in legs:
        t = np.linspace(0.0, leg.duration_s, 20)
        q, _, _ = leg.at(t)
        p = np.array([robot.fk(qi)[:3, 3] for qi in q])
        off = np.cross(p - p_a, (p_b - p_a) / np.linalg.norm(p_b - p_a))
        assert np.linalg.norm(off, axis=1).max() < 0.01
        assert p[:, 0].max() <= arm.wall_x
    assert np.allclose(legs[0].q0, q_a) and np.allclose(legs[-1].q1, q_end)


def test_a_carry_blocked_on_both_ways_names_both():
    robot = Iiwa14()
    q_a, q_b = _ends(robot)
    arm = _WallArm(wall_x=robot.fk(q_a)[0, 3] - 0.05)  # even the start is past the wall
    both = "the wall along the gripper's straight line.*straight in joint space"
    with pytest.raises(InfeasibleError, match=both):
        _carry(arm, Timeline("grasp1", q_a), 2, q_a, q_b, T_TCP, MotionLimits.iiwa14(),
               _Way(None, 0.0, None))  # fmt: skip
