import numpy as np
import pybullet as p
import pytest

from plans.errors import LayupError
from plans.robot.model import (
    N_JOINTS,
    Iiwa14,
    JointLimits,
    Payload,
    jacobian_derivatives,
    manipulability,
    manipulability_gradient,
)
from plans.robot.se3 import make_transform, rot_z


@pytest.fixture(scope="module")
def robot():
    return Iiwa14()


@pytest.fixture(scope="module")
def bullet(robot):
    cid = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    body = p.loadURDF(robot.urdf_path, useFixedBase=True, physicsClientId=cid)
    yield cid, body
    p.disconnect(cid)


def _bullet_links(cid, body, q):
    for j in range(N_JOINTS):
        p.resetJointState(body, j, q[j], physicsClientId=cid)
    out = []
    for j in range(N_JOINTS):
        st = p.getLinkState(body, j, computeForwardKinematics=True, physicsClientId=cid)
        R = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        out.append(make_transform(R, np.array(st[4])))
    return np.array(out)


def test_datasheet_limits_replace_urdf_placeholders(robot):
    lim = robot.limits
    assert np.allclose(np.rad2deg(lim.q_max), [170, 120, 170, 120, 170, 120, 175])
    assert np.allclose(np.rad2deg(lim.qd_max), [85, 85, 100, 75, 130, 135, 135])
    assert np.allclose(lim.tau_max, [320, 320, 176, 176, 110, 40, 40])
    with pytest.raises(LayupError):
        JointLimits(lim.q_max, lim.q_min, lim.qd_max, lim.tau_max)
    with pytest.raises(LayupError):
        JointLimits(lim.q_min, lim.q_max, -lim.qd_max, lim.tau_max)


def test_fk_matches_pybullet_links_and_flange(robot, bullet):
    cid, body = bullet
    rng = np.random.default_rng(1)
    for q in robot.random_configurations(rng, 25):
        T_bullet = _bullet_links(cid, body, q)
        T_ours = robot.fk_links(q)[1:]
        # getLinkState hands poses over in single precision (0.1575 comes back as
        # 0.15749999881): agreement to float32 resolution is all it can show.
        assert np.abs(T_ours - T_bullet).max() < 5e-7
        flange = T_bullet[-1] @ robot.T_link7_flange
        assert np.abs(robot.fk(q) - flange).max() < 5e-7


def test_flange_height_at_zero_is_datasheet_reach(robot):
    # 360 + 420 + 400 + 126 mm: base to flange with the arm stretched upwards.
    assert np.allclose(robot.fk(np.zeros(7))[:3, 3], [0.0, 0.0, 1.306], atol=1e-9)


def test_batched_fk_matches_single(robot):
    rng = np.random.default_rng(2)
    Q = robot.random_configurations(rng, 50)
    T_tcp = make_transform(rot_z(0.3), np.array([0.01, 0.02, 0.15]))
    TB = robot.fk_batch(Q, T_tcp)
    TL = robot.fk_links_batch(Q)
    for i, q in enumerate(Q):
        assert np.abs(TB[i] - robot.kinematics(q, T_tcp)[0]).max() < 1e-12
        assert np.abs(TL[i] - robot.fk_links(q)).max() < 1e-12


def test_jacobian_matches_finite_differences(robot):
    rng = np.random.default_rng(3)
    T_tcp = make_transform(rot_z(0.5), np.array([0.0, 0.03, 0.17]))
    eps = 1e-6
    for q in robot.random_configurations(rng, 10):
        T, J = robot.kinematics(q, T_tcp)
        for i in range(N_JOINTS):
            dq = np.zeros(N_JOINTS)
            dq[i] = eps
            Tp = robot.kinematics(q + dq, T_tcp)[0]
            Tm = robot.kinematics(q - dq, T_tcp)[0]
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * eps)
            W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * eps) @ T[:3, :3].T
            w = np.array([W[2, 1], W[0, 2], W[1, 0]])
            assert np.allclose(J[:3, i], v, atol=1e-8)
            assert np.allclose(J[3:, i], w, atol=1e-8)


def test_jacobian_derivatives_match_finite_differences(robot):
    rng = np.random.default_rng(4)
    T_tcp = make_transform(np.eye(3), np.array([0.02, 0.0, 0.2]))
    eps = 1e-6
    q = robot.random_configurations(rng, 1)[0]
    dJ = jacobian_derivatives(robot.jacobian(q, T_tcp))
    for i in range(N_JOINTS):
        dq = np.zeros(N_JOINTS)
        dq[i] = eps
        fd = (robot.jacobian(q + dq, T_tcp) - robot.jacobian(q - dq, T_tcp)) / (2 * eps)
        assert np.abs(dJ[i] - fd).max() < 1e-7


def test_manipulability_properties(robot):
    rng = np.random.default_rng(5)
    # Stretched arm: axes 1, 3, 5, 7 coincide and the elbow is straight.
    assert robot.manipulability(np.zeros(7)) < 1e-9
    q = np.array([0.3, 0.7, -0.4, -1.4, 0.5, 1.1, 0.2])
    J = robot.jacobian(q)
    sigma = robot.manipulability(q)
    assert sigma > 0.01
    assert np.isclose(sigma, np.sqrt(np.linalg.det(J @ J.T)))
    assert np.isclose(sigma, np.prod(np.linalg.svd(J, compute_uv=False)))
    # Joint 1 only turns the whole arm about the base z axis: manipulability is unchanged.
    q2 = q.copy()
    q2[0] += 1.0
    assert np.isclose(robot.manipulability(q2), sigma)
    # A TCP offset changes the reference point but not the determinant.
    T_tcp = make_transform(np.eye(3), np.array([0.05, 0.0, 0.2]))
    assert np.isclose(robot.manipulability(q, T_tcp), sigma)
    Qs = robot.random_configurations(rng, 20)
    batch = manipulability(np.array([robot.jacobian(x) for x in Qs]))
    assert np.allclose(batch, [robot.manipulability(x) for x in Qs])
    s, grad = manipulability_gradient(J, jacobian_derivatives(J))
    eps = 1e-6
    fd = [
        (robot.manipulability(q + eps * e) - robot.manipulability(q - eps * e)) / (2 * eps)
        for e in np.eye(7)
    ]
    assert np.isclose(s, sigma)
    assert np.allclose(grad, fd, atol=1e-7)


def test_gravity_torques_match_pybullet_and_grow_with_payload(robot, bullet):
    cid, body = bullet
    rng = np.random.default_rng(6)
    for q in robot.random_configurations(rng, 5):
        tau_b = p.calculateInverseDynamics(
            body, q.tolist(), [0.0] * 7, [0.0] * 7, physicsClientId=cid
        )
        assert np.allclose(robot.gravity_torques(q), tau_b, atol=1e-8)
    q = np.array([0.0, 1.2, 0.0, -0.5, 0.0, 0.4, 0.0])
    loaded = Iiwa14(payload=Payload(2.0, np.array([0.0, 0.0, 0.1])))
    # Joint 2 carries the horizontal lever arm of the extra 2 kg.
    assert abs(loaded.gravity_torques(q)[1]) > abs(robot.gravity_torques(q)[1]) + 5.0
    eps = 1e-6
    d = loaded.gravity_torques_derivative(q)
    fd = np.column_stack(
        [
            (loaded.gravity_torques(q + eps * e) - loaded.gravity_torques(q - eps * e)) / (2 * eps)
            for e in np.eye(7)
        ]
    )
    assert np.allclose(d, fd, atol=1e-6)


def test_bad_inputs_raise_layup_errors(robot):
    with pytest.raises(LayupError):
        robot.fk_batch(np.zeros((3, 6)))
    with pytest.raises(LayupError):
        Payload(-1.0)
    with pytest.raises(LayupError):
        Iiwa14(urdf_path="/nonexistent/robot.urdf")


def test_many_distinct_tcps_stay_correct(robot):
    # Each new TCP becomes a pinocchio frame; the cache restarts past its bound.
    q = np.array([0.3, 0.5, -0.2, -1.0, 0.4, 0.8, 0.1])
    T_f = robot.fk(q)
    for i in range(150):
        T_tcp = make_transform(rot_z(0.01 * i), np.array([0.0, 0.001 * i, 0.1]))
        T, J = robot.kinematics(q, T_tcp)
        assert np.allclose(T, T_f @ T_tcp, atol=1e-12)
    assert robot.pinocchio_model.nframes < 16 + 70
    with pytest.raises(LayupError):
        robot.kinematics(q, np.diag([2.0, 1.0, 1.0, 1.0]))
