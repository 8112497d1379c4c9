"""The workspace guard's iiwa 14 kinematics against PyBullet's model of the same arm."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pybullet_data
import pytest

from cell.hal.kinematics import FLANGE_OFFSET_M, flange_positions, position_jacobian


@pytest.fixture(scope="module")
def iiwa():
    client = pb.connect(pb.DIRECT)
    body = pb.loadURDF(
        pybullet_data.getDataPath() + "/kuka_iiwa/model.urdf", useFixedBase=True,
        physicsClientId=client,
    )  # fmt: skip
    yield client, body
    pb.disconnect(client)


def pybullet_flange(iiwa, q):
    client, body = iiwa
    for j in range(7):
        pb.resetJointState(body, j, q[j], physicsClientId=client)
    state = pb.getLinkState(body, 6, computeForwardKinematics=True, physicsClientId=client)
    R = np.array(pb.getMatrixFromQuaternion(state[5])).reshape(3, 3)
    return np.array(state[4]) + R[:, 2] * FLANGE_OFFSET_M


def test_flange_matches_pybullet(iiwa):
    rng = np.random.default_rng(7)
    qs = rng.uniform(-2.0, 2.0, size=(20, 7))
    ours = flange_positions(qs)
    theirs = np.array([pybullet_flange(iiwa, q) for q in qs])
    np.testing.assert_allclose(ours, theirs, atol=1e-6)


def test_upright_arm_reaches_its_full_height():
    np.testing.assert_allclose(
        flange_positions(np.zeros(7)), [0, 0, 0.36 + 0.42 + 0.40 + 0.126], atol=1e-12
    )


def test_jacobian_matches_pybullet(iiwa):
    client, body = iiwa
    q = np.array([0.3, -0.4, 0.2, -1.2, 0.5, 0.7, -0.3])
    pybullet_flange(iiwa, q)
    zeros = [0.0] * 7
    J_lin, _ = pb.calculateJacobian(
        body, 6, [0, 0, FLANGE_OFFSET_M], q.tolist(), zeros, zeros, physicsClientId=client
    )
    np.testing.assert_allclose(position_jacobian(q), np.array(J_lin), atol=1e-5)
