"""One emulated iiwa arm: joint position tracking and a torque-level Cartesian impedance law.

Runs inside the world's physics loop (one ``control()`` per physics step); it never steps the
simulation itself and knows nothing of the HAL (drivers translate commands into calls here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pybullet as pb

from plans.robot.model import Iiwa14
from sim._impedance import control_torques as _compiled_control
from sim._impedance import control_work_size, pack_params
from sim.urdf import FINGER_LINKS, FLANGE_LINK, ROLLER_LINK, TCP_LINK, ToolSpec, arm_urdf

N_JOINTS = 7
#: KUKA LBR iiwa 14 R820 datasheet joint speeds, deg/s (the URDF's 10 rad/s is a placeholder).
IIWA14_MAX_SPEED_DEG_S = np.array([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])
IIWA14_MAX_TORQUE_NM = np.array([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0])

#: Apparent Cartesian mass the impedance damping is designed for, kg (roughly the iiwa's
#: end-effector inertia in the drape poses); damping = 2 zeta sqrt(K m).
APPARENT_MASS_KG = 4.0
#: Rotational stiffness and damping that keep the tool's orientation, N m/rad and N m s/rad.
#: The HAL's impedance command sets translational stiffness only.
ROT_STIFFNESS_NM_RAD = 150.0
ROT_DAMPING_NMS_RAD = 6.0
#: Nullspace damping (and weak posture spring) keeping the redundant elbow from drifting.
NULL_DAMPING_NMS_RAD = 2.0
NULL_STIFFNESS_NM_RAD = 5.0
#: Summed squared joint speed below which a resting arm may be put to sleep, (rad/s)^2.
SLEEP_THRESHOLD_RAD2_S2 = 1e-6
#: The roller's elastomer cover: contact stiffness and damping, N/m and N s/m. A rigid contact
#: chatters at the physics rate under torque control (impulses alternate 0 / 2F every step);
#: a compliant cover, as real drape rollers have, makes the contact force continuous. The
#: roller touches through one contact sphere; these are the cover's values over its width
#: (earlier three spheres of 4e4 N/m and 400 N s/m each).
ROLLER_CONTACT_STIFFNESS_N_M = 1.2e5
ROLLER_CONTACT_DAMPING_NS_M = 1200.0


#: Regularisation of J J^T in the nullspace projector.
_JJT_REG_VALUE = 1e-6


@dataclass(frozen=True)
class Impedance:
    """Impedance parameters: stiffness along the tool axes, N/m, (3,); force along tool z, N."""

    stiffness_n_m: np.ndarray
    contact_force_n: float
    damping_ratio: float = 0.8


class Arm:
    """An iiwa 14 with its tool in a PyBullet client.

    Args:
        client: PyBullet client id.
        name: Name of the arm (its device name).
        T_world_robot: Base pose in the world, 4x4.
        tool: The tool it carries.
        max_torque_nm: Motor torque bounds, N m, (7,).
        q0_rad: Initial joint positions, rad, (7,).
        max_speed_rad_s: Joint speed bounds of the emulated motors, rad/s, (7,).
        sleep_at_rest: Let the physics engine put the arm to sleep (Bullet's deactivation)
            after it has held a position perfectly still for 2 s; see :meth:`_sleep_allowed`.
        dt_s: The physics time step, s (the impedance law's damping is implicit over it).
    """

    def __init__(
        self,
        client: int,
        name: str,
        T_world_robot: np.ndarray,
        tool: ToolSpec,
        max_torque_nm: np.ndarray,
        q0_rad: np.ndarray,
        max_speed_rad_s: np.ndarray | None = None,
        sleep_at_rest: bool = False,
        dt_s: float = 1e-3,
    ) -> None:
        self.client, self.name, self.tool = client, name, tool
        self.sleep_at_rest = bool(sleep_at_rest)
        self.dt_s = float(dt_s)
        self.T_world_robot = np.array(T_world_robot, dtype=float)
        self.max_torque_nm = np.asarray(max_torque_nm, dtype=float)
        self._min_torque_nm = -self.max_torque_nm
        quat = _quat(self.T_world_robot[:3, :3])
        self.body = pb.loadURDF(
            arm_urdf(tool),
            self.T_world_robot[:3, 3].tolist(),
            quat,
            useFixedBase=True,
            flags=pb.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=client,
        )
        names = {
            pb.getJointInfo(self.body, j, physicsClientId=client)[12].decode(): j
            for j in range(pb.getNumJoints(self.body, physicsClientId=client))
        }
        self.tcp_link = names[TCP_LINK]
        self.link_names = names
        if tool.kind == "roller":
            self.contact_links: tuple[int, ...] = (names[ROLLER_LINK],)
            payload_tool = tool.roller
            self.T_flange_tcp = tool.roller.T_flange_tcp
        elif tool.kind == "gripper":
            self.contact_links = tuple(names[n] for n in FINGER_LINKS)
            payload_tool = tool.gripper
            self.T_flange_tcp = tool.gripper.T_flange_tcp
        else:
            self.contact_links, payload_tool, self.T_flange_tcp = (), None, np.eye(4)
        self.model = Iiwa14(payload=payload_tool.payload if payload_tool else None)
        self._dynamics: tuple[np.ndarray, ...] | None = None
        self.joints = list(range(N_JOINTS))
        # Datasheet speeds bound the motors, not the URDF's 10 rad/s placeholder.
        speeds = np.radians(IIWA14_MAX_SPEED_DEG_S) if max_speed_rad_s is None else max_speed_rad_s
        for j in self.joints:
            pb.changeDynamics(
                self.body, j, maxJointVelocity=float(speeds[j]), physicsClientId=client
            )
        if tool.kind == "roller":
            # The roller spins freely on its axle, so the mold resists it only by rolling
            # friction; the fixed contact sphere stands in for it with almost no sliding friction.
            pb.changeDynamics(self.body, self.contact_links[0], lateralFriction=0.02,
                              contactStiffness=ROLLER_CONTACT_STIFFNESS_N_M,
                              contactDamping=ROLLER_CONTACT_DAMPING_NS_M,
                              physicsClientId=client)  # fmt: skip
            # Only touching points enter the solver. Bullet keeps up to 4 points per sphere in
            # the manifold, most of them on neighbouring triangles a fraction of a millimetre
            # away, which carry no force under the compliant cover yet cost three solver rows
            # each (measured: forces unchanged to 1e-5 N, solver setup 36 -> 11 rows a step).
            # It must be set before the first contact: a manifold keeps the value it was made with.
            pb.changeDynamics(self.body, self.contact_links[0], contactProcessingThreshold=0.0,
                              physicsClientId=client)  # fmt: skip
        if self.sleep_at_rest:
            # Sleep only when every joint is at rest to (1 mrad/s)^2 summed, not Bullet's
            # default of 0.05 (rad/s)^2, under which a slow arm would freeze mid-motion.
            pb.changeDynamics(self.body, -1, sleepThreshold=SLEEP_THRESHOLD_RAD2_S2,
                              physicsClientId=client)  # fmt: skip
        self.reset(q0_rad)
        self._torque_cmd = np.zeros(N_JOINTS)
        self._ref_q: np.ndarray | None = None
        self._ref_qd: np.ndarray | None = None
        self._ref_T: np.ndarray | None = None
        self._ref_i = 0
        self.impedance: Impedance | None = None
        self._hold_T: np.ndarray | None = None
        self.external_force_world = np.zeros(3)

    # -- state ---------------------------------------------------------------------------

    def reset(self, q_rad: np.ndarray) -> None:
        """Teleport the joints to ``q_rad`` at rest and hold there (setup only)."""
        q = np.asarray(q_rad, dtype=float)
        for j in self.joints:
            pb.resetJointState(self.body, j, float(q[j]), 0.0, physicsClientId=self.client)
        self.impedance = None
        self._ref_q = None
        self._position_hold(q)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions, rad, and velocities, rad/s, each (7,)."""
        s = pb.getJointStates(self.body, self.joints, physicsClientId=self.client)
        return np.array([x[0] for x in s]), np.array([x[1] for x in s])

    def applied_torques(self) -> np.ndarray:
        """Torques the joint motors applied in the last step, N m, (7,)."""
        if self.impedance is not None:
            return self._torque_cmd.copy()
        s = pb.getJointStates(self.body, self.joints, physicsClientId=self.client)
        return np.clip([x[3] for x in s], -self.max_torque_nm, self.max_torque_nm)

    def T_world_tcp(self) -> np.ndarray:
        """The TCP pose in the world, 4x4 (from the simulator's link state)."""
        ls = pb.getLinkState(
            self.body, self.tcp_link, computeForwardKinematics=True, physicsClientId=self.client
        )
        T = np.eye(4)
        T[:3, :3] = np.array(pb.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        T[:3, 3] = ls[4]
        return T

    @property
    def busy(self) -> bool:
        """True while a trajectory is being followed."""
        return self._ref_q is not None

    def reference(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The reference sent in the last step: ``(q, qd, qdd)``, or None when not following.

        The acceleration is the difference of the last two velocity references over a step.
        """
        ref = self._ref_q
        if ref is None:
            return None
        i = max(self._ref_i - 1, 0)
        qd = self._ref_qd[i]
        qdd = (qd - self._ref_qd[i - 1]) / self.dt_s if i > 0 else np.zeros(N_JOINTS)
        return ref[i].copy(), qd.copy(), qdd

    # -- commands ------------------------------------------------------------------------

    def follow(self, q_ref: np.ndarray, qd_ref: np.ndarray) -> None:
        """Track per-step joint references (m, 7) from the next physics step on."""
        self._ref_q, self._ref_qd, self._ref_i = q_ref, qd_ref, 0
        self._sleep_allowed(False)
        if self.impedance is not None:
            # In impedance mode the trajectory moves the spring's equilibrium pose (kept in the
            # robot's base frame, where the control law works).
            self._ref_T = self.model.fk_batch(q_ref, self.T_flange_tcp)
        else:
            self._ref_T = None

    def hold(self) -> None:
        """Stop following and hold the present position (or pose, in impedance mode)."""
        q, _ = self.joint_state()
        self._ref_q = None
        if self.impedance is not None:
            self._hold_T = self.model.kinematics(q, self.T_flange_tcp)[0]
            self._hold_q = q
        else:
            self._position_hold(q)

    def set_impedance(self, imp: Impedance | None) -> None:
        """Enter torque-level impedance control around the present pose, or leave it."""
        q, _ = self.joint_state()
        self._ref_q = None
        if imp is None:
            self.impedance = None
            self._position_hold(q)
            return
        self._sleep_allowed(False)
        if self.impedance is None:
            # Torque control needs the default velocity motors switched off first, or they
            # would fight the commanded torques.
            pb.setJointMotorControlArray(
                self.body, self.joints, pb.VELOCITY_CONTROL, forces=[0.0] * N_JOINTS,
                physicsClientId=self.client,
            )  # fmt: skip
        self.impedance = imp
        self._stiffness_n_m = np.asarray(imp.stiffness_n_m, dtype=float).copy()
        self._damping_n_s_m = 2.0 * imp.damping_ratio * np.sqrt(
            self._stiffness_n_m * APPARENT_MASS_KG
        )
        self._force_ff_n = np.array([0.0, 0.0, float(imp.contact_force_n)])
        self._damping6 = np.concatenate([self._damping_n_s_m, [ROT_DAMPING_NMS_RAD] * 3])
        gains = np.array([self.dt_s, ROT_STIFFNESS_NM_RAD, NULL_STIFFNESS_NM_RAD,
                          NULL_DAMPING_NMS_RAD, _JJT_REG_VALUE])  # fmt: skip
        # The compiled step's constants in one vector, and its scratch: a compiled call's
        # dispatch costs about 0.15 us per array argument.
        self._control_params = pack_params(
            *self.dynamics_parameters(), self._stiffness_n_m, self._damping6, self._force_ff_n,
            self.max_torque_nm, gains,
        )  # fmt: skip
        self._control_work = np.empty(control_work_size(N_JOINTS))
        self._control_state = np.empty((2, N_JOINTS))
        self._hold_T = self.model.kinematics(q, self.T_flange_tcp)[0]
        self._hold_q = q

    def set_contact_force(self, force_n: float) -> None:
        """Change the feed-forward contact force under impedance, keeping the motion going."""
        if self.impedance is None:
            raise ValueError("the contact force is an impedance-mode setting")
        self._force_ff_n = np.array([0.0, 0.0, float(force_n)])
        self._control_params = pack_params(
            *self.dynamics_parameters(), self._stiffness_n_m, self._damping6, self._force_ff_n,
            self.max_torque_nm, np.asarray(self._control_params[-5:]),
        )  # fmt: skip

    def _position_hold(self, q: np.ndarray) -> None:
        self._hold_q = np.asarray(q, dtype=float).copy()
        self._send_position(self._hold_q, np.zeros(N_JOINTS))
        self._sleep_allowed(True)

    def _sleep_allowed(self, allowed: bool) -> None:
        """Wake the arm up, and say whether the engine may put it to sleep once it is still.

        A sleeping body is skipped by the dynamics and the solver until something wakes it:
        a contact with an awake body (Bullet wakes the whole island) or one of our commands.
        Bullet wakes a body neither for new motor targets nor for external forces (both
        checked: a sleeping arm ignores them), so every command that changes what the motors
        do comes through here, and force-spike faults call :meth:`wake`. Only an arm holding a
        position may sleep; one following a trajectory or under impedance control never does (its
        torques change every step).
        """
        if not self.sleep_at_rest:
            return
        state = pb.ACTIVATION_STATE_ENABLE_SLEEPING if allowed else (
            pb.ACTIVATION_STATE_DISABLE_SLEEPING
        )
        pb.changeDynamics(self.body, -1, activationState=state | pb.ACTIVATION_STATE_WAKE_UP,
                          physicsClientId=self.client)  # fmt: skip

    def wake(self) -> None:
        """Wake the arm if it sleeps (before an external force acts on it)."""
        if self.sleep_at_rest:
            pb.changeDynamics(self.body, -1, activationState=pb.ACTIVATION_STATE_WAKE_UP,
                              physicsClientId=self.client)  # fmt: skip

    def _send_position(self, q: np.ndarray, qd: np.ndarray) -> None:
        pb.setJointMotorControlArray(
            self.body,
            self.joints,
            pb.POSITION_CONTROL,
            targetPositions=q.tolist(),
            targetVelocities=qd.tolist(),
            forces=self.max_torque_nm.tolist(),
            positionGains=[0.3] * N_JOINTS,
            velocityGains=[1.0] * N_JOINTS,
            physicsClientId=self.client,
        )

    # -- the control law, once per physics step --------------------------------------------

    def control(self) -> None:
        """Send this step's motor commands."""
        ref = self._ref_q
        if self.impedance is None:
            if ref is not None:
                i = self._ref_i
                self._send_position(ref[i], self._ref_qd[i])
                self._advance()
            return
        if ref is not None:
            i = self._ref_i
            T_d, q_null = self._ref_T[i], ref[i]
            self._advance()
            if self._ref_q is None:
                self._hold_T, self._hold_q = T_d, q_null
        else:
            T_d, q_null = self._hold_T, self._hold_q
        self._impedance_torques(T_d, q_null)

    def _advance(self) -> None:
        self._ref_i += 1
        if self._ref_i >= len(self._ref_q):
            last = self._ref_q[-1]
            self._ref_q = None
            if self.impedance is None:
                self._position_hold(last)

    def dynamics_parameters(self) -> tuple[np.ndarray, ...]:
        """The emulated arm's own model for :func:`sim._impedance.arm_terms` (built once).

        Joint placements, masses, centres and inertias come from the URDF the simulator
        loaded (the tool's links merged into the last joint's body, as Bullet moves them), so
        the gravity and Coriolis torques are the simulator's inverse dynamics (to 1e-13 N m)
        and the mass matrix is the emulated arm's. The TCP is the planner's (flange pose times
        ``T_flange_tcp``), the frame trajectories and held poses are given in. Gravity is the
        world's (0, 0, -9.81) m/s^2 in the base frame.
        """
        if self._dynamics is None:
            m = pin.buildModelFromUrdf(arm_urdf(self.tool))
            joints = range(1, N_JOINTS + 1)
            if any(m.joints[i].shortname() != "JointModelRZ" for i in joints):
                raise ValueError("the emulated arm's joints must all turn about their z axes")
            flange = m.frames[m.getFrameId(FLANGE_LINK)]
            if flange.parentJoint != N_JOINTS:
                raise ValueError("the flange must be fixed to the last joint")
            self._dynamics = (
                np.array([m.jointPlacements[i].homogeneous for i in joints]),
                np.array([m.inertias[i].mass for i in joints]),
                np.array([m.inertias[i].lever for i in joints]),
                np.array([m.inertias[i].inertia for i in joints]),
                flange.placement.homogeneous @ self.T_flange_tcp,
                self.T_world_robot[:3, :3].T @ np.array([0.0, 0.0, -9.81]),
            )
        return self._dynamics

    def _impedance_torques(self, T_d: np.ndarray, q_null: np.ndarray) -> None:
        """One step of the impedance law (:func:`impedance_law`, compiled).

        ``T_d`` is in the robot's base frame. The TCP pose and Jacobian, the mass matrix and
        the gravity and Coriolis torques (the simulator's own model,
        :meth:`dynamics_parameters`) and the law are one compiled call
        (:func:`sim._impedance.control_torques`) on the joint state, the desired pose and
        posture, and the constants packed once in :meth:`set_impedance`; it writes the torques
        into ``_torque_cmd`` and allocates nothing. The joint state goes in as one (2, 7)
        array, filled from the transposed rows PyBullet returns.
        """
        s = pb.getJointStates(self.body, self.joints, physicsClientId=self.client)
        rows = zip(*s, strict=True)
        state = self._control_state
        state[0] = next(rows)
        state[1] = next(rows)
        tau = self._torque_cmd
        _compiled_control(state, T_d, q_null, self._control_params, self._control_work, tau)
        pb.setJointMotorControlArray(
            self.body, self.joints, pb.TORQUE_CONTROL, forces=tau.tolist(),
            physicsClientId=self.client,
        )  # fmt: skip

    # -- contact -------------------------------------------------------------------------

    def tool_contacts(self, other_body: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Contact between the tool and ``other_body`` from the last physics step.

        Returns:
            ``(force_world (3,), torque_world (3,) about the TCP, normal_sum_n)``: the force the
            body exerts on the tool (normal plus friction), its moment, and the summed normal
            force magnitudes, N.
        """
        rows = [
            (c[9], *c[7], c[10], *c[11], c[12], *c[13], *c[5])
            for link in self.contact_links
            for c in pb.getContactPoints(
                bodyA=self.body, bodyB=other_body, linkIndexA=link, physicsClientId=self.client
            )
        ]
        if not rows:
            return np.zeros(3), np.zeros(3), 0.0
        a = np.array(rows)
        f = a[:, 0:1] * a[:, 1:4] + a[:, 4:5] * a[:, 5:8] + a[:, 8:9] * a[:, 9:12]
        r = a[:, 12:15] - self.T_world_tcp()[:3, 3]
        torque = np.cross(r, f).sum(axis=0)
        return f.sum(axis=0), torque, float(a[:, 0].sum())

    def tool_normal_force_n(self, other_body: int) -> float:
        """Summed normal force between the tool and ``other_body`` in the last step, N.

        The third value of :meth:`tool_contacts` without the forces and moments (the force
        probes and the ply's tack test call this often).
        """
        return float(sum(
            c[9]
            for link in self.contact_links
            for c in pb.getContactPoints(
                bodyA=self.body, bodyB=other_body, linkIndexA=link, physicsClientId=self.client
            )
        ))  # fmt: skip



def impedance_law(
    q: np.ndarray,
    qd: np.ndarray,
    T: np.ndarray,
    J: np.ndarray,
    M_upper: np.ndarray,
    T_d: np.ndarray,
    q_null: np.ndarray,
    stiffness: np.ndarray,
    damping6: np.ndarray,
    force_ff: np.ndarray,
    bias: np.ndarray,
    tau_max: np.ndarray,
    dt: float,
    rot_stiffness: float = ROT_STIFFNESS_NM_RAD,
    null_stiffness: float = NULL_STIFFNESS_NM_RAD,
    null_damping: float = NULL_DAMPING_NMS_RAD,
    jjt_reg: float = 1e-6,
) -> np.ndarray:
    """The torque-level Cartesian impedance law, N m, (7,) (the readable reference).

    Everything in the robot's base frame (the law is frame-invariant): TCP pose ``T`` and
    Jacobian ``J`` (rows v, omega) at ``q``, desired pose ``T_d``. A spring along the desired
    tool axes plus the commanded force ``force_ff`` (along tool z when pressing), a rotational
    spring on the skew part of ``R_d R^T`` (the sine of the angle about its axis: exact enough
    for a restoring moment, free of a log's branch cuts), a posture spring in the task's
    nullspace, gravity and Coriolis ``bias``, clipped to ``tau_max``.

    Damping is implicit (backward Euler): the damping torque acts on the joint speed the next
    step will have under it, ``-D (M + dt D)^-1 M qd``, not on today's speed. An explicit
    ``-D qd`` is unstable once ``dt D / M`` exceeds 2 on some mode, and the wrist's roll (the
    roller spinning about its TCP's z, 0.0014 kg m^2) reaches 4.7 with the rotational and
    nullspace damping: it rang at 500 Hz and the contact force alternated by +-1.7 N from one
    step to the next. ``M_upper`` (upper triangle read) is the joint-space mass matrix (the
    emulated arm's, see :meth:`Arm.dynamics_parameters`).
    """
    M = np.triu(M_upper) + np.triu(M_upper, 1).T
    R_d = T_d[:3, :3]
    e_tool = (T_d[:3, 3] - T[:3, 3]) @ R_d
    E = R_d @ T[:3, :3].T
    wrench = np.concatenate([
        R_d @ (stiffness * e_tool + force_ff),
        0.5 * rot_stiffness * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]),
    ])  # fmt: skip
    null = np.eye(N_JOINTS) - J.T @ np.linalg.solve(J @ J.T + jjt_reg * np.eye(6), J)
    Jt = np.vstack([R_d.T @ J[:3], J[3:]])
    D = Jt.T @ np.diag(damping6) @ Jt + null_damping * null
    qd_next = np.linalg.solve(M + dt * D, M @ qd)
    tau = J.T @ wrench + null @ (null_stiffness * (q_null - q)) - D @ qd_next + bias
    return np.clip(tau, -tau_max, tau_max)

def _quat(R: np.ndarray) -> list[float]:
    """Quaternion (x, y, z, w) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()
