"""The compiled impedance law against its numpy reference, and the implicit damping's point."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from plans.robot.model import Iiwa14
from plans.robot.tools import Roller
from sim import arm as sa
from sim._impedance import impedance_torques
from sim.urdf import ToolSpec


def _state(rng: np.random.Generator, model: Iiwa14, T_flange_tcp: np.ndarray):
    q = rng.uniform(-1.5, 1.5, 7)
    qd = rng.normal(0.0, 0.3, 7)
    T, J = model.kinematics(q, T_flange_tcp)
    M = pin.crba(model.pinocchio_model, model.pinocchio_model.createData(), q).copy()
    T_d = T.copy()
    T_d[:3, 3] += rng.normal(0.0, 0.005, 3)
    a = rng.normal(0.0, 0.05, 3)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    T_d[:3, :3] = T[:3, :3] @ (np.eye(3) + K + 0.5 * K @ K)  # near a rotation; any R_d will do
    return q, qd, T, J, M, T_d


def test_compiled_law_matches_the_numpy_reference():
    rng = np.random.default_rng(3)
    roller = Roller()
    model = Iiwa14(payload=roller.payload)
    stiffness = np.array([3000.0, 3000.0, 2000.0])
    damping6 = np.concatenate([2 * 0.8 * np.sqrt(stiffness * sa.APPARENT_MASS_KG),
                               [sa.ROT_DAMPING_NMS_RAD] * 3])  # fmt: skip
    force = np.array([0.0, 0.0, 20.0])
    tau_max = sa.IIWA14_MAX_TORQUE_NM
    for _ in range(20):
        q, qd, T, J, M, T_d = _state(rng, model, roller.T_flange_tcp)
        q_null = q + rng.normal(0.0, 0.1, 7)
        bias = rng.normal(0.0, 5.0, 7)
        args = (q, qd, T, J, M, T_d, q_null, stiffness, damping6, force, bias, tau_max, 1e-3)
        ref = sa.impedance_law(*args)
        got = impedance_torques(*args, sa.ROT_STIFFNESS_NM_RAD, sa.NULL_STIFFNESS_NM_RAD,
                                sa.NULL_DAMPING_NMS_RAD, 1e-6)  # fmt: skip
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)


def test_implicit_damping_cannot_overshoot_the_light_wrist():
    # One joint of inertia m under damping d: explicit Euler multiplies its speed by
    # (1 - dt d / m) per step (|.| > 1 past dt d / m = 2: ringing); the implicit law by
    # m / (m + dt d), in (0, 1) for any damping.
    m, d, dt = 0.0014, 6.6, 1e-3
    assert abs(1 - dt * d / m) > 1
    M = np.diag([2.5, 2.8, 1.0, 0.9, 0.02, 0.05, m])
    J = np.zeros((6, 7))
    J[5, 6] = 1.0  # the tool's roll is joint 7
    qd = np.zeros(7)
    qd[6] = 1.0
    T = np.eye(4)
    tau = sa.impedance_law(np.zeros(7), qd, T, J, M, T, np.zeros(7), np.zeros(3),
                           np.array([0, 0, 0, 0, 0, d]), np.zeros(3), np.zeros(7),
                           np.full(7, 1e3), dt, null_damping=0.0)  # fmt: skip
    qd_after = qd[6] + dt * tau[6] / m
    assert 0 < qd_after < 1


def test_arm_terms_are_the_simulators_own_model():
    # Pose, Jacobian, mass matrix and gravity + Coriolis of the compiled controller against
    # pinocchio on the emulated arm's URDF and PyBullet's inverse dynamics of the loaded arm.
    import pybullet as pb

    from sim._impedance import arm_terms
    from sim.urdf import FLANGE_LINK, ToolSpec, arm_urdf

    tool = ToolSpec("roller")
    T_world_robot = np.eye(4)
    T_world_robot[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    client = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=client)
        arm = sa.Arm(client, "a", T_world_robot, tool, sa.IIWA14_MAX_TORQUE_NM, np.zeros(7))
        params = arm.dynamics_parameters()
        m = pin.buildModelFromUrdf(arm_urdf(tool))
        d = m.createData()
        rng = np.random.default_rng(5)
        for _ in range(5):
            q, qd = rng.uniform(-2.0, 2.0, 7), rng.uniform(-2.0, 2.0, 7)
            T, J, M, bias = arm_terms(q, qd, *params)
            T_ref, J_ref = arm.model.kinematics(q, arm.T_flange_tcp)
            np.testing.assert_allclose(T, T_ref, atol=1e-12)
            np.testing.assert_allclose(J, J_ref, atol=1e-12)
            M_ref = pin.crba(m, d, q)
            np.testing.assert_allclose(M, np.triu(M_ref) + np.triu(M_ref, 1).T, atol=1e-12)
            pin_bias = pin.rnea(m, d, q, qd, np.zeros(7))
            np.testing.assert_allclose(bias, pin_bias, atol=1e-10)
            sim_bias = pb.calculateInverseDynamics(arm.body, q.tolist(), qd.tolist(),
                                                   [0.0] * 7, physicsClientId=client)  # fmt: skip
            np.testing.assert_allclose(bias, sim_bias, atol=1e-10)
        assert m.frames[m.getFrameId(FLANGE_LINK)].parentJoint == 7
    finally:
        pb.disconnect(physicsClientId=client)


def test_arm_step_is_the_law_on_the_arms_own_terms():
    # The per-step call (packed constants, scratch, state read from the simulator) against the
    # numpy law on the allocating arm_terms; and a scratch left dirty by one step changes
    # nothing in the next.
    import pybullet as pb

    from sim._impedance import arm_terms, control_torques, control_work_size

    client = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=client)
        q0 = np.array([0.0, 0.5, 0.0, -1.2, 0.0, 1.0, 0.0])
        arm = sa.Arm(client, "a", np.eye(4), ToolSpec("roller"), sa.IIWA14_MAX_TORQUE_NM, q0)
        arm.set_impedance(sa.Impedance(np.array([3000.0, 3000.0, 2000.0]), 20.0))
        params = arm.dynamics_parameters()
        rng = np.random.default_rng(7)

        def reference(q, qd, T_d, q_null):
            T, J, M, bias = arm_terms(q, qd, *params)
            return sa.impedance_law(q, qd, T, J, M, T_d, q_null, arm._stiffness_n_m,
                                    arm._damping6, arm._force_ff_n, bias, arm.max_torque_nm,
                                    arm.dt_s)  # fmt: skip

        work = np.full(control_work_size(7), np.nan)
        tau = np.empty(7)
        for _ in range(10):
            q, qd = rng.uniform(-2.0, 2.0, 7), rng.normal(0.0, 0.5, 7)
            T_d = arm_terms(q + rng.normal(0.0, 0.02, 7), qd, *params)[0]
            q_null = q + rng.normal(0.0, 0.1, 7)
            control_torques(np.array([q, qd]), T_d, q_null, arm._control_params, work, tau)
            np.testing.assert_allclose(tau, reference(q, qd, T_d, q_null), rtol=1e-9, atol=1e-9)
        for _ in range(20):
            arm.control()
            pb.stepSimulation(physicsClientId=client)
        q, qd = arm.joint_state()
        arm._impedance_torques(arm._hold_T, arm._hold_q)
        np.testing.assert_allclose(arm.applied_torques(),
                                   reference(q, qd, arm._hold_T, arm._hold_q),
                                   rtol=1e-9, atol=1e-9)  # fmt: skip
    finally:
        pb.disconnect(physicsClientId=client)
