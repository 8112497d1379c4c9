"""TCP choice for placement: the wrist screened with the tool, layer 1 on the TCPs layer 2
uses, and layer 2's TCPs assigned again for a placement with the capability map."""

import numpy as np

from plans.placement.exact import ExactEvaluator
from plans.placement.layer1 import Layer1, Score
from plans.placement.tasks import cone_options, placement_roller
from plans.placement.types import Placement
from plans.robot.model import Iiwa14
from plans.robot.spheres import wrist_spheres
from plans.robot.tcp_assignment import flange_poses

NEAR = Placement(0.0, -0.55, np.pi / 2)


class Wall:
    """Solid where y > 0: a vertical face in the plane y = 0."""

    def distance(self, p):
        return np.maximum(-np.asarray(p)[:, 1], 0.0)


def test_layer1_options_are_the_assigned_tcps_cone(small_task):
    # Every option of a waypoint is its assigned TCP tilted about the waypoint's y axis.
    T_wp = np.concatenate(small_task.T_mold_waypoints)
    tcp = np.concatenate(small_task.T_flange_tcp)
    n_main = len(small_task.cone_tilts)
    for i in (0, len(T_wp) // 2, len(T_wp) - 1):
        T_f = small_task.T_mold_flange_options[i, :n_main]
        T_tcp = T_f @ tcp[i]  # the TCP frame at each option
        assert np.allclose(T_tcp[:, :3, 3], T_wp[i, :3, 3], atol=1e-9)
        assert np.allclose(T_tcp[:, :3, 1], T_wp[i, :3, 1], atol=1e-9)  # axle kept
    assert small_task.T_mold_flange_any is not None
    assert small_task.T_mold_flange_any.shape[:2] == small_task.any_valid.shape


def test_cone_options_reject_a_wrist_in_the_mold():
    # A roller pressing sideways on a wall with the flange hanging parallel to it: the tool
    # clears the wall, the wrist (links 6-7) does not.
    robot = Iiwa14()
    roller = placement_roller()
    wall = Wall()
    T_wp = np.eye(4)  # travel up the wall, axle along x, pressing into it (+y)
    T_wp[:3, :3] = np.column_stack([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    theta, T_c = roller.tcp_candidates(np.deg2rad(10.0))
    side = T_c[np.argmin(np.abs(theta - np.pi / 2))][None]
    tool_only = roller.spheres()
    _, ok_tool = cone_options(T_wp[None], side, np.zeros(1), wall, tool_only, 0.002)
    from plans.robot.spheres import with_wrist

    _, ok_wrist = cone_options(T_wp[None], side, np.zeros(1), wall, with_wrist(tool_only, robot),
                               0.002)
    assert ok_tool.all() and not ok_wrist.any()
    assert len(wrist_spheres(robot).radii) > 0


def test_score_prefers_assigned_reach_among_equal_violations():
    a = Score(0, 0.5, 0.1, assigned_violations=0)
    b = Score(0, 0.9, 0.1, assigned_violations=3)
    c = Score(1, 1.0, 0.2, assigned_violations=0)
    assert sorted([c, b, a], key=Score.key) == [a, b, c]


def test_guided_tcps_avoid_orientations_the_map_rejects(cmap, small_task, field_d):
    assert ExactEvaluator(small_task, placement_roller(), field_d).guided_targets(NEAR, 0) is None
    ev = ExactEvaluator(small_task, placement_roller(), field_d, cmap=cmap)
    tilts = small_task.cone_tilts
    # From a base off to the side, some candidates are out of reach: wherever one candidate
    # is reachable, the guided assignment picks a reachable one.
    side = Placement(0.55, -0.2, np.pi)
    guided = 0
    for k in range(len(small_task.T_mold_waypoints)):
        tg = ev.guided_targets(side, k)
        if tg is None:
            continue
        guided += 1
        T_wp = small_task.T_mold_waypoints[k]
        T_f = flange_poses(T_wp, small_task.tcp_candidates, tilts)  # (n, k, t, 4, 4)
        T_b = np.einsum("ij,nktjl->nktil", side.T_robot_mold, T_f)
        any_ok = cmap.accepts(T_b.reshape(-1, 4, 4)).reshape(T_f.shape[:3]).any(axis=(1, 2))
        for i, (t, ok) in enumerate(zip(tg, any_ok, strict=True)):
            if not ok:
                continue
            T_c = flange_poses(T_wp[i : i + 1], t.T_flange_tcp[None], tilts).reshape(-1, 4, 4)
            assert cmap.accepts(np.einsum("ij,njk->nik", side.T_robot_mold, T_c)).any()
    assert guided > 0


def test_layer1_counts_reach_with_any_tcp(cmap, small_task):
    layer1 = Layer1(small_task, cmap)
    (s,) = layer1.score_vectors(NEAR.as_vector())
    assert s.violations <= s.assigned_violations
