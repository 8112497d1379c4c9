import itertools

import numpy as np
import pytest
from robot_test_fields import Ball, HalfSpace

from plans.errors import InfeasibleError, LayupError
from plans.robot.se3 import angle_between, make_transform, rot_y
from plans.robot.tcp_assignment import COLLISION_COST, assign_tcps, flange_poses
from plans.robot.tools import Roller


def _waypoint(p, tilt):
    # z into the surface (down), rotated about y by ``tilt`` as on a curved mold.
    R = rot_y(np.pi) @ rot_y(tilt)
    return make_transform(R, np.asarray(p, dtype=float))


def _brute_force(node, z, weight):
    n, m = node.shape
    best = (np.inf, None)
    for seq in itertools.product(range(m), repeat=n):
        c = node[0, seq[0]]
        for i in range(1, n):
            c += node[i, seq[i]] + weight * angle_between(z[i - 1, seq[i - 1]], z[i, seq[i]])
        best = min(best, (c, seq))
    return best


def test_shortest_path_matches_brute_force_on_a_small_case():
    roller = Roller()
    _, T_c = roller.tcp_candidates(np.deg2rad(30.0))  # 7 candidates
    T_wp = np.array([_waypoint([0.01 * i, 0.0, 0.0], t) for i, t in enumerate([0.0, 0.5, -0.4])])
    res = assign_tcps(T_wp, T_c[::2], change_weight=0.7)  # 4 candidates per waypoint
    T_f = flange_poses(T_wp, T_c[::2], np.zeros(1))[:, :, 0]
    z = T_f[..., :3, 2]
    node = angle_between(z, np.array([0.0, 0.0, -1.0]))
    cost, seq = _brute_force(node, z, 0.7)
    assert np.isclose(res.cost, cost)
    assert tuple(res.candidate) == seq
    assert res.collision_free
    # The chosen flange poses put the chosen TCP on the waypoint.
    for i in range(3):
        assert np.allclose(res.T_mold_flange[i] @ res.T_flange_tcp[i], T_wp[i])


def test_tcp_choice_keeps_the_flange_vertical_on_a_tilted_surface():
    roller = Roller()
    theta, T_c = roller.tcp_candidates()
    tilt = np.deg2rad(40.0)
    T_wp = np.array([_waypoint([0.0, 0.0, 0.0], tilt), _waypoint([0.01, 0.0, 0.0], tilt)])
    res = assign_tcps(T_wp, T_c)
    # Contacting the roller 40 degrees off its bottom leaves the flange pointing down.
    assert np.allclose(np.abs(theta[res.candidate]), tilt)
    assert res.cost < 1e-9
    fixed = flange_poses(T_wp, T_c[[9]], np.zeros(1))[0, 0, 0]
    assert angle_between(fixed[:3, 2], np.array([0.0, 0.0, -1.0])) == pytest.approx(tilt)


def test_colliding_nodes_are_avoided_and_all_colliding_raises():
    roller = Roller()
    theta, T_c = roller.tcp_candidates(np.deg2rad(30.0))
    spheres = roller.spheres()
    T_wp = np.array([_waypoint([0.02 * i, 0.0, 0.0], 0.0) for i in range(3)])
    flat = HalfSpace([0.0, 0.0, 1.0], 0.0)  # the surface the waypoints lie on
    res = assign_tcps(T_wp, T_c, field=flat, tool_spheres=spheres, clearance_m=0.005)
    assert res.collision_free and res.cost < 1e-9
    # A small obstacle where the fork stands with the straight TCP at waypoint 1.
    straight = int(np.argmin(np.abs(theta)))
    fork = flange_poses(T_wp[1:2], T_c[straight : straight + 1], np.zeros(1))[0, 0, 0]
    p_fork = fork[:3, :3] @ spheres.centers_flange[0] + fork[:3, 3]
    post = _Union(flat, Ball(p_fork, 0.005))
    res_p = assign_tcps(T_wp, T_c, field=post, tool_spheres=spheres, clearance_m=0.005)
    assert res_p.collision_free and 0.0 < res_p.cost < COLLISION_COST
    assert res_p.candidate[1] != straight
    raised = HalfSpace([0.0, 0.0, 1.0], 0.05)  # swallows the tool at every waypoint
    res_r = assign_tcps(T_wp, T_c, field=raised, tool_spheres=spheres)
    assert not res_r.collision_free and res_r.cost >= 3 * COLLISION_COST
    with pytest.raises(InfeasibleError):
        assign_tcps(T_wp, T_c, field=raised, tool_spheres=spheres, require_collision_free=True)


class _Union:
    def __init__(self, *fields):
        self.fields = fields

    def distance(self, p):
        return np.min([f.distance(p) for f in self.fields], axis=0)


def test_bad_inputs():
    with pytest.raises(LayupError):
        assign_tcps(np.eye(4), np.eye(4)[None])
    with pytest.raises(LayupError):
        assign_tcps(np.eye(4)[None], np.eye(4)[None], field=HalfSpace([0, 0, 1], 0.0))
