import numpy as np
from robot_test_fields import Ball, HalfSpace

from plans.robot.model import Iiwa14
from plans.robot.spheres import SphereModel, distance_gradient
from plans.robot.tools import Roller


def test_sphere_centres_batched_match_single_and_follow_links():
    robot = Iiwa14()
    model = SphereModel(robot, Roller())
    rng = np.random.default_rng(0)
    Q = robot.random_configurations(rng, 5)
    C = model.centers_batch(Q)
    for q, c in zip(Q, C, strict=True):
        assert np.allclose(model.centers(q), c)
        T = robot.fk_links(q)
        s = model.spheres
        for k in (0, len(s) // 2, len(s) - 1):
            T_l = T[s.link[k]]
            assert np.allclose(T_l[:3, :3] @ s.centers_link[k] + T_l[:3, 3], c[k])


def test_clearance_to_a_plane_and_its_jacobian():
    robot = Iiwa14()
    model = SphereModel(robot, Roller())
    table = HalfSpace([0.0, 0.0, 1.0], 0.2)
    q = np.array([0.2, 0.9, -0.3, -1.2, 0.4, 1.0, 0.1])
    T_mold_base = np.eye(4)
    clr, dclr = model.clearance_and_jacobian(q, table, T_mold_base)
    c = model.centers(q)
    expected = np.maximum(c[:, 2] - 0.2, 0.0) - model.spheres.radii
    assert np.allclose(clr, expected)
    eps = 1e-6
    for i in range(7):
        e = np.zeros(7)
        e[i] = eps
        fd = model.clearance(q + e, table, T_mold_base) - model.clearance(q - e, table, T_mold_base)
        assert np.allclose(dclr[:, i], fd / (2 * eps), atol=1e-6)
    # The base stands on the plane's far side: lifting the table by the base height collides.
    assert model.clearance(q, HalfSpace([0, 0, 1], 0.05), T_mold_base).min() < 0.0


def test_distance_gradient_falls_back_to_differencing_the_field():
    ball = Ball([0.5, 0.0, 0.3], 0.1)
    p = np.array([[0.8, 0.1, 0.2], [0.5, 0.5, 0.3]])
    g = distance_gradient(ball, p)
    expect = (p - ball.c) / np.linalg.norm(p - ball.c, axis=1, keepdims=True)
    assert np.allclose(g, expect, atol=1e-5)


def test_wrist_spheres_follow_the_flange_pose_whatever_the_configuration():
    from plans.robot.spheres import with_wrist, wrist_spheres

    robot = Iiwa14()
    w = wrist_spheres(robot)
    # Links 6 and 7 behind the flange; every sphere of theirs inside one of the wrist's.
    assert w.centers_flange[:, 2].min() < -0.12 and not w.contact.any()
    model = SphereModel(robot)
    s = model.spheres
    for q in robot.random_configurations(np.random.default_rng(3), 5):
        T_f = robot.fk(q)
        c = model.centers(q)[s.link >= 6]
        r = s.radii[s.link >= 6]
        cw = (T_f[:3, :3] @ w.centers_flange.T + T_f[:3, 3:4]).T
        inner = np.linalg.norm(c[:, None] - cw[None], axis=2) + r[:, None] - w.radii[None]
        assert np.all(inner.min(axis=1) <= 1e-9)
    both = with_wrist(Roller().spheres(), robot)
    assert len(both.radii) == len(Roller().spheres().radii) + len(w.radii)


def _collision_hull_points(link: int) -> np.ndarray:
    """Vertices of link ``link``'s collision mesh in the emulated arm (link frame, m)."""
    from pathlib import Path

    import trimesh

    from plans.robot.model import default_urdf_path

    mesh = trimesh.load(Path(default_urdf_path()).parent / "meshes" / f"link_{link}.stl")
    return np.asarray(mesh.convex_hull.vertices)  # PyBullet collides a moving mesh's hull


def test_the_arm_spheres_cover_the_links_the_emulator_collides():
    # Every vertex of links 1-7's collision hulls inside the arm's spheres (1 mm slack), at
    # configurations PyBullet poses: the clearance the planners compute is a lower bound.
    import pybullet as pb

    from plans.robot.model import default_urdf_path
    from plans.robot.spheres import arm_spheres

    robot = Iiwa14()
    s = arm_spheres(robot)
    hulls = {i: _collision_hull_points(i) for i in range(1, 8)}
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(default_urdf_path(), useFixedBase=True, physicsClientId=cid)
        worst = 0.0
        for q in robot.random_configurations(np.random.default_rng(0), 5):
            for j in range(7):
                pb.resetJointState(body, j, q[j], physicsClientId=cid)
            T = robot.fk_links(q)
            centres = np.einsum("mij,mj->mi", T[s.link][:, :3, :3], s.centers_link)
            centres += T[s.link][:, :3, 3]
            for i, V in hulls.items():
                st = pb.getLinkState(body, i - 1, computeForwardKinematics=True,
                                     physicsClientId=cid)  # fmt: skip
                R = np.array(pb.getMatrixFromQuaternion(st[5])).reshape(3, 3)
                W = V @ R.T + np.array(st[4])
                out = np.linalg.norm(W[:, None] - centres[None], axis=2) - s.radii[None]
                worst = max(worst, float(out.min(axis=1).max()))
    finally:
        pb.disconnect(cid)
    assert worst <= 1e-3, f"a link's collision hull reaches {worst * 1e3:.1f} mm past the spheres"
