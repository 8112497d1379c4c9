"""The emulated cell in one PyBullet DIRECT client, stepped by the program (never real-time).

Table, mold, arms with tools, ply, heater and depth cameras; devices are added by name and
looked up by the drivers. It imports ``plans`` (mold, ply, robot model), never ``cell``.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from plans.drape.result import DrapeResult, drape_job
from plans.errors import LayupError
from plans.job import Job, builtin_job, load_job
from plans.mold import Mold, heightfield_solid_mesh
from sim import faults as flt
from sim.arm import IIWA14_MAX_SPEED_DEG_S, IIWA14_MAX_TORQUE_NM, Arm
from sim.camera import DepthNoise, Pinhole, apply_noise
from sim.heater import HeaterModel
from sim.ply import EmulatedPly, MaterialMismatch, RollerState
from sim.render import SceneRenderer
from sim.render_worker import RenderWorker, WorkerScene
from sim.urdf import ROLLER_LINK, ToolSpec

log = logging.getLogger(__name__)

#: Half size of the table top, m; its top face is the world's z = 0 plane.
TABLE_HALF_EXTENTS_M = (1.2, 1.2, 0.02)
#: Largest mold render mesh handed to PyBullet, vertices.
MAX_RENDER_VERTICES = 60_000
#: Bullet's contact breaking threshold, m (its default is 2 cm): how far from touching a
#: contact point stays in its manifold, and how far every body's broad-phase box is padded.
#: With the roller's one contact sphere on the 1 cm contact mesh the rolling force's std
#: (100 Hz samples, `layup bench sim`) was 1.2 N at 2 cm and 0.7 N at 1 mm; the roller moves
#: 0.03 mm a step, so 1 mm loses no contact. Bullet keeps it per process, not per client.
CONTACT_BREAKING_THRESHOLD_M = 0.001
#: Where the pictures of the cell (a run's video) are seen from and looked at, m, and their
#: horizontal field of view, deg: the table's front corner, high enough to see the ply between
#: the arms.
PICTURE_EYE_M = np.array([0.9, -1.35, 1.25])
PICTURE_TARGET_M = np.array([0.0, 0.0, 0.1])
PICTURE_HFOV_DEG = 55.0
#: A folded arm pose clear of the mold, rad.
Q_PARK = np.array([0.0, 0.35, 0.0, -1.7, 0.0, 1.1, 0.0])


@dataclass(frozen=True)
class WorldOptions:
    """How the emulated cell is built.

    Attributes:
        mold: Built-in job (and mold) name whose ply is laid up.
        job: The job whose ply is laid up instead: a job file's path or ``builtin:NAME`` (the
            job a plan was made for, so that the emulated ply is the planned one).
        T_world_mold: Nominal mold pose on the table, 4x4.
        physics_hz: Physics and control rate, Hz.
        ply_hz: Rate at which the ply settles, Hz.
        mismatch: Emulated vs planned ply material.
        ply: Whether to emulate the ply at all.
        ply_at_start: The ply is in the cell from the start; False: it comes with
            :meth:`World.load_ply`, after the setup phase (registration sees a bare mold).
        ply_contact: Keep free ply nodes off the mold (needs the mold's distance field).
        noise: Depth camera error model.
        heater_time_constant_s: Air temperature time constant, s.
        contact_mesh_step_m: Grid step of the mold's collision mesh, m.
        render_worker: Render depth (and its noise) in a child process. The cameras then
            stream at ``camera_hz`` while they are read (from a capture until two periods
            after it): every period the world hands the scene to the worker and steps on, and
            a capture returns the newest frame at least one period old (a streaming camera's
            one-frame latency; the frame's stamp says when it was taken). The first capture
            of a stream waits for a frame of the present scene.
        camera_hz: Frame rate of the streaming cameras, Hz.
        render_layers: Render each moving body in its own layer, kept while it is still
            and cropped to where it is in the image (``sim.render.SceneRenderer``); False
            renders all of them over the whole image every frame. Same pictures either way.
        seed: Seed of every random draw in the world (camera noise, random faults).
        sleep_at_rest: Let Bullet put an arm that holds a position perfectly still for 2 s to
            sleep (skipped by dynamics and solver until a command, a force-spike fault or a
            contact with an awake body wakes it). A resting arm's state is then exactly what
            it would be awake, at a fraction of the cost; arms that move or press under
            impedance never sleep. False simulates every arm every step.
        ply_worker: Settle the ply in a child process (``sim.ply_worker``) while the physics
            steps on; its positions are collected when read. The ply is the same as settled
            in the loop, update for update.
    """

    mold: str = "D"
    job: str | None = None
    T_world_mold: np.ndarray = field(default_factory=lambda: np.eye(4))
    physics_hz: float = 1000.0
    ply_hz: float = 25.0
    mismatch: MaterialMismatch = MaterialMismatch()
    ply: bool = True
    ply_at_start: bool = True
    ply_contact: bool = True
    noise: DepthNoise = DepthNoise()
    heater_time_constant_s: float = 1.5
    contact_mesh_step_m: float = 0.01
    render_worker: bool = False
    camera_hz: float = 5.0
    render_layers: bool = True
    seed: int = 0
    sleep_at_rest: bool = True
    ply_worker: bool = False


@dataclass
class GripperModel:
    """The logical state of a gripper's fingers and air jet.

    ``mounted_on`` names the arm carrying the fingers (the cell configuration's key).
    """

    name: str
    mounted_on: str | None
    closed: bool = False
    holding: bool = False
    air_pulses: int = 0


@dataclass
class CameraModel:
    """A depth camera's pose, intrinsics and frame counter."""

    name: str
    T_world_camera: np.ndarray
    intrinsics: Pinhole
    index: int
    frames: int = 0
    stream: list[tuple[int, float]] = field(default_factory=list)
    read_until_s: float = -np.inf


class CameraFailure(RuntimeError):
    """A frame was lost (a camera-dropout fault in "fail" mode)."""


class World:
    """The emulated cell.

    Args:
        options: How to build it.
        mold: The mold (else the built-in job's).
        drape: The drape result of the job (else computed from the built-in job).
    """

    def __init__(
        self,
        options: WorldOptions | None = None,
        mold: Mold | None = None,
        drape: DrapeResult | None = None,
    ) -> None:
        self.options = opt = options or WorldOptions()
        self.lock = threading.RLock()
        self.dt_s = 1.0 / opt.physics_hz
        self.steps = 0
        self.faults = flt.FaultInjector()
        self.client = pb.connect(pb.DIRECT)
        c = self.client
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(self.dt_s, physicsClientId=c)
        pb.setPhysicsEngineParameter(contactBreakingThreshold=CONTACT_BREAKING_THRESHOLD_M,
                                     physicsClientId=c)  # fmt: skip
        self._worker: RenderWorker | None = None
        if opt.render_worker:
            self._worker = RenderWorker(layers=opt.render_layers)
            self.renderer = WorkerScene(self._worker)
        else:
            self.renderer = SceneRenderer(layers=opt.render_layers)
        self._frame_every = max(1, int(round(opt.physics_hz / opt.camera_hz)))
        self._next_frame_step = self._frame_every
        self._frame_index = 0
        self._ply_sent: np.ndarray | None = None
        # Frame requests waiting for the ply worker's solve in flight when they were taken.
        self._deferred: list[tuple] = []
        T_table = np.eye(4)
        T_table[2, 3] = -TABLE_HALF_EXTENTS_M[2]
        box = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS_M,
                                      physicsClientId=c)  # fmt: skip
        self.table = pb.createMultiBody(0, box, -1, T_table[:3, 3].tolist(), physicsClientId=c)
        self.renderer.add_static_box("table", np.array(TABLE_HALF_EXTENTS_M), T_table)
        source = opt.job or f"builtin:{opt.mold}"
        self.job = _job(source)
        if mold is None or drape is None:
            if mold is None:
                _, mold, drape = _job_drape(source)
            else:
                drape = drape_job(self.job, mold)[1]
        self.mold, self.drape = mold, drape
        self.T_world_mold_nominal = np.array(opt.T_world_mold, dtype=float)
        self.T_world_mold = self.T_world_mold_nominal.copy()
        verts, faces = mold.mesh_arrays()
        # The contact mesh is coarser than the rendered one: a roller on a 2.5 mm mesh overlaps
        # hundreds of triangles and the contact search then dominates the step; at 1 cm the
        # chord error on a 0.1 m radius is 0.1 mm.
        cverts, cfaces = heightfield_solid_mesh(mold, opt.contact_mesh_step_m)
        col = pb.createCollisionShape(
            pb.GEOM_MESH,
            vertices=cverts.tolist(),
            indices=cfaces.reshape(-1).tolist(),
            flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
            physicsClientId=c,
        )
        self.mold_body = pb.createMultiBody(0, col, -1, *_pose(self.T_world_mold),
                                            physicsClientId=c)  # fmt: skip
        if len(verts) > MAX_RENDER_VERTICES:
            # PyBullet refuses visual meshes past about 10^5 vertices; a coarser grid (still
            # finer than a camera pixel's footprint on the mold) renders the same surface.
            step = 0.0025 * 1.05 * float(np.sqrt(len(verts) / MAX_RENDER_VERTICES))
            verts, faces = heightfield_solid_mesh(mold, step)
        self.renderer.add_static_mesh("mold", verts, faces, self.T_world_mold)
        self.arms: dict[str, Arm] = {}
        self.grippers: dict[str, GripperModel] = {}
        self.heaters: dict[str, HeaterModel] = {}
        self.cameras: dict[str, CameraModel] = {}
        self.ply: EmulatedPly | None = None
        if opt.ply and opt.ply_at_start:
            self.ply = self._make_ply()
        self._ply_every = max(1, int(round(opt.physics_hz / opt.ply_hz)))
        self._ply_key: bytes | None = None
        # Wrinkle faults set up on the ply: (fault handle, its nodes) until the fault ends.
        self._wrinkles: list[tuple[int, np.ndarray]] = []
        self._controllers: list[Callable[[], None]] = []
        self._clock: threading.Thread | None = None
        self._clock_stop = threading.Event()
        #: Wall time spent so far in the ply, the cameras (in this process), the arms'
        #: controllers and the physics engine's steps, s.
        self.ply_time_s = 0.0
        self.render_time_s = 0.0
        self.control_time_s = 0.0
        self.physics_time_s = 0.0

    def _make_ply(self) -> EmulatedPly:
        d = self.drape
        stage = np.asarray(d.expert.stage)
        # The layup starts with the seed region tacked; a single seed node would leave the ply
        # hanging from a point, so take the first stages up to a patch of at least 3 x 3.
        levels = np.unique(stage)
        counts = np.array([(stage <= s).sum() for s in levels])
        first = stage <= levels[min(int(np.searchsorted(counts, 9)), len(levels) - 1)]
        pairs = np.array([gp.nodes for gp in d.expert.grasp_points], dtype=int)
        dist = self.mold.distance_field() if self.options.ply_contact else None
        job = self.job
        return EmulatedPly(
            d.drape.nodes,
            job.ply.link_m,
            job.material,
            self.options.mismatch,
            initially_tacked=first,
            grasp_pairs=pairs if len(pairs) else None,
            distance=dist,
            worker=self.options.ply_worker,
        )

    # -- building ------------------------------------------------------------------------

    def add_arm(
        self,
        name: str,
        T_world_robot: np.ndarray,
        tool: str = "none",
        max_torque_nm: np.ndarray | None = None,
        max_speed_rad_s: np.ndarray | None = None,
        q0_rad: np.ndarray | None = None,
    ) -> Arm:
        """Place an iiwa carrying ``tool`` (``roller``, ``gripper`` or ``none``)."""
        with self.lock:
            if name in self.arms:
                raise ValueError(f"the world already has an arm named {name!r}")
            spec = ToolSpec(tool)
            arm = Arm(
                self.client,
                name,
                T_world_robot,
                spec,
                IIWA14_MAX_TORQUE_NM if max_torque_nm is None else max_torque_nm,
                Q_PARK if q0_rad is None else q0_rad,
                np.radians(IIWA14_MAX_SPEED_DEG_S) if max_speed_rad_s is None else max_speed_rad_s,
                sleep_at_rest=self.options.sleep_at_rest,
                dt_s=self.dt_s,
            )
            # The base stands on the table: that contact carries no information.
            pb.setCollisionFilterPair(arm.body, self.table, -1, -1, 0, physicsClientId=self.client)
            pb.setCollisionFilterPair(arm.body, self.table, 0, -1, 0, physicsClientId=self.client)
            self.arms[name] = arm
            self.renderer.add_arm(name, spec, arm.T_world_robot)
            return arm

    def add_gripper(self, name: str, mounted_on: str | None) -> GripperModel:
        """Add a gripper's state; ``mounted_on`` names the arm carrying its fingers (or None)."""
        with self.lock:
            g = GripperModel(name, mounted_on)
            self.grippers[name] = g
            return g

    def add_heater(self, name: str) -> HeaterModel:
        """Add a heater nozzle."""
        with self.lock:
            h = HeaterModel(time_constant_s=self.options.heater_time_constant_s)
            self.heaters[name] = h
            return h

    def add_camera(self, name: str, T_world_camera: np.ndarray, k: Pinhole) -> CameraModel:
        """Add a depth camera with its optical-frame pose and intrinsics."""
        with self.lock:
            cam = CameraModel(name, np.array(T_world_camera, float), k, len(self.cameras))
            self.cameras[name] = cam
            return cam

    def close(self) -> None:
        """Stop the clock and disconnect (idempotent)."""
        self.stop_clock()
        with self.lock:
            if self.client >= 0:
                try:
                    pb.disconnect(physicsClientId=self.client)
                except pb.error:
                    pass
                self.client = -1
            self.renderer.close()
            if self.ply is not None:
                self.ply.close()

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- time ----------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Emulator time since the world was built, s."""
        return self.steps * self.dt_s

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` steps, running controllers, faults and the ply."""
        with self.lock:
            c = self.client
            arms = list(self.arms.values())
            perf = time.perf_counter
            for _ in range(int(n)):
                t = self.time_s
                if self.faults.entries or self._wrinkles:
                    self._apply_faults(t)
                t0 = perf()
                for arm in arms:
                    arm.control()
                for fn in self._controllers:
                    fn()
                t1 = perf()
                pb.stepSimulation(physicsClientId=c)
                self.control_time_s += t1 - t0
                self.physics_time_s += perf() - t1
                self.steps += 1
                if self.ply is not None and self.steps % self._ply_every == 0:
                    self._update_ply()
                if self._worker is not None and self.steps >= self._next_frame_step:
                    self._trigger_frames()
                if self._deferred and not self.ply.settling:
                    self._send_deferred()

    def run(self, seconds: float) -> None:
        """Advance by ``seconds`` of emulator time."""
        self.step(int(round(seconds / self.dt_s)))

    def run_until(self, done: Callable[[], bool], timeout_s: float, chunk: int = 10) -> bool:
        """Step until ``done()`` or ``timeout_s`` of emulator time passed; return ``done()``."""
        end = self.time_s + timeout_s
        while not done():
            if self.time_s >= end:
                return False
            self.step(chunk)
        return True

    def add_controller(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` before every physics step (test probes, extra loads)."""
        self._controllers.append(fn)

    def start_clock(self, realtime_factor: float = 10.0) -> None:
        """Step the world from a background thread at ``realtime_factor`` x wall time.

        For devices polled without anyone commanding motion (a heater warming up); the
        world's lock serialises it with the drivers' own stepping.
        """
        if self._clock is not None:
            return
        self._clock_stop.clear()
        chunk_s = 0.01

        def tick() -> None:
            while not self._clock_stop.is_set():
                t0 = time.perf_counter()
                self.step(int(round(chunk_s / self.dt_s)))
                spare = chunk_s / realtime_factor - (time.perf_counter() - t0)
                if spare > 0:
                    self._clock_stop.wait(spare)

        self._clock = threading.Thread(target=tick, name="sim-clock", daemon=True)
        self._clock.start()

    def stop_clock(self) -> None:
        """Stop the background clock (if running)."""
        if self._clock is not None:
            self._clock_stop.set()
            self._clock.join()
            self._clock = None

    # -- faults ----------------------------------------------------------------------------

    def inject(self, fault: flt.Fault, at_s: float | None = None) -> None:
        """Inject ``fault`` now (or at emulator time ``at_s``)."""
        with self.lock:
            self.faults.schedule(fault, self.time_s if at_s is None else at_s)
            if at_s is None:
                self._apply_faults(self.time_s)

    def _apply_faults(self, t: float) -> None:
        for f in self.faults.due(t):
            if isinstance(f, flt.MoldMisplacement):
                self.set_mold_pose(self.T_world_mold_nominal @ f.offset())
            elif isinstance(f, flt.GraspSlip) and self.ply is not None:
                n = self.ply.release(f.gripper)
                g = self.grippers.get(f.gripper)
                if g is not None and g.closed:
                    g.holding = False
                log.info("fault: grasp slip on %s released %d nodes", f.gripper, n)
        for f in self.faults.active(t, flt.ForceSpike):
            arm = self.arms.get(f.arm)
            if arm is not None:
                arm.wake()
                pos = arm.T_world_tcp()[:3, 3]
                pb.applyExternalForce(
                    arm.body, arm.tcp_link, list(f.force_n), pos.tolist(), pb.WORLD_FRAME,
                    physicsClientId=self.client,
                )  # fmt: skip
        for handle, f in self.faults.starting(t, flt.Wrinkle):
            self._start_wrinkle(handle, f)
        for handle, nodes in list(self._wrinkles):
            if not self.faults.in_force(handle, t):
                # Over or cleared: the bump stays until a pressed roller passes over it.
                self.ply.end_wrinkle(nodes)
                self._wrinkles.remove((handle, nodes))
                log.info("fault: wrinkle over; %d nodes can be rolled flat", int(nodes.sum()))

    def _start_wrinkle(self, handle: int, f: flt.Wrinkle) -> None:
        """Bunch the ply up ahead of ``f.arm``'s roller (see ``EmulatedPly.wrinkle``)."""
        arm = self.arms.get(f.arm)
        if self.ply is None or arm is None or arm.tool.kind != "roller":
            log.warning("fault: wrinkle on %s did nothing (no ply, or no roller on it)", f.arm)
            return
        link = arm.link_names[ROLLER_LINK]
        ls = pb.getLinkState(arm.body, link, computeLinkVelocity=1, computeForwardKinematics=True,
                             physicsClientId=self.client)  # fmt: skip
        roller = self.roller_state(arm, normal_force_n=0.0)  # the force plays no part here
        nodes = self.ply.wrinkle(roller, self.T_world_mold, f.height_m, f.width_m,
                                 velocity_world=np.array(ls[6]))  # fmt: skip
        if not nodes.any():
            log.info("fault: wrinkle on %s did nothing (no untacked ply ahead)", f.arm)
            return
        self._wrinkles.append((handle, nodes))
        log.info("fault: wrinkle on %s lifted %d nodes by up to %.1f mm", f.arm,
                 int(nodes.sum()), 1e3 * f.height_m)  # fmt: skip

    def external_tool_force(self, arm: str) -> np.ndarray:
        """Force the force-spike faults apply to an arm's tool right now, world frame, N."""
        with self.lock:
            f = np.zeros(3)
            for spike in self.faults.active(self.time_s, flt.ForceSpike):
                if spike.arm == arm:
                    f += spike.force_n
            return f

    def timed_out(self, device: str) -> bool:
        """True while a device-timeout fault silences ``device``."""
        with self.lock:
            active = self.faults.active(self.time_s, flt.DeviceTimeout)
            return any(f.device == device for f in active)

    def set_mold_pose(self, T_world_mold: np.ndarray) -> None:
        """Move the emulated mold (and the ply conformed to it)."""
        with self.lock:
            self.T_world_mold = np.array(T_world_mold, dtype=float)
            pb.resetBasePositionAndOrientation(self.mold_body, *_pose(self.T_world_mold),
                                               physicsClientId=self.client)  # fmt: skip
            self._send_deferred()  # frames taken before the move show the mold unmoved
            self.renderer.move_static("mold", self.T_world_mold)
            for arm in self.arms.values():
                arm.wake()  # a mold moved into a resting tool must push it

    # -- tools and the ply -----------------------------------------------------------------

    def roller_state(self, arm: Arm, normal_force_n: float | None = None) -> RollerState:
        """The roller's axle pose, size and the normal force the mold exerts on it.

        ``normal_force_n`` is that force when the caller has just read it.
        """
        ls = pb.getLinkState(arm.body, arm.link_names[ROLLER_LINK], computeForwardKinematics=True,
                             physicsClientId=self.client)  # fmt: skip
        T = np.eye(4)
        T[:3, :3] = np.array(pb.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        T[:3, 3] = ls[4]
        if normal_force_n is None:
            normal_force_n = arm.tool_normal_force_n(self.mold_body)
        r = arm.tool.roller
        return RollerState(T, r.radius_m, r.width_m, normal_force_n)

    def roller_force_n(self, arm_name: str) -> float:
        """Summed normal force between an arm's tool and the mold in the last step, N."""
        with self.lock:
            return self.arms[arm_name].tool_normal_force_n(self.mold_body)

    def _tcp_poses(self, names: object) -> dict[str, np.ndarray]:
        """World TCP poses of the arms carrying the grippers ``names`` (if mounted).

        A hand hold (``hand:<gripper>``, an operator presenting the ply) is posed in the mold
        frame, so its pose is the mold's.
        """
        poses = {}
        for name in names:
            if name.startswith("hand:"):
                poses[name] = self.T_world_mold
                continue
            g = self.grippers.get(name)
            if g is not None and g.mounted_on in self.arms:
                poses[name] = self.arms[g.mounted_on].T_world_tcp()
        return poses

    def _update_ply(self) -> None:
        ply = self.ply
        t0 = time.perf_counter()
        for arm in self.arms.values():
            if arm.tool.kind == "roller":
                # The force first: a roller pressing too lightly tacks nothing, whatever its pose.
                force = arm.tool_normal_force_n(self.mold_body)
                if force >= ply.tack_force_n:
                    ply.tack_under(self.roller_state(arm, force), self.T_world_mold)
        # Only grippers the ply hangs from bound it (the others' poses cost link-state reads).
        attached = self._tcp_poses([*ply.holds, *ply.stuck, *ply.gaps])
        # A quasi-static ply whose boundary conditions did not change is still in equilibrium.
        key = (
            ply.tacked.tobytes()
            + ply.wrinkled.tobytes()
            + b"".join(np.round(attached[n], 6).tobytes() + n.encode() for n in sorted(attached))
            + self.T_world_mold.tobytes()
        )
        if key != self._ply_key:
            # A frame still waiting for the solve in flight gets it before the next solve.
            self._send_deferred()
            ply.update(self.T_world_mold, attached)
            self._ply_key = key
        self.ply_time_s += time.perf_counter() - t0

    def ply_deviation_m(self) -> tuple[float, float]:
        """``(max, mean)`` distance of the conformed ply nodes from the planned drape, m.

        Conformed nodes are those laid on the mold (tacked, or pressed into a wrinkle), each
        compared with its place in the fully draped net (``drape.drape.nodes``), both in the
        mold frame; ``(0, 0)`` while none is. For the run's record only: the real cell cannot
        measure it, so nothing may steer by it.

        Raises:
            LayupError: The world emulates no ply.
        """
        with self.lock:
            ply = self._need_ply()
            done = ply.conformed
            if not done.any():
                return 0.0, 0.0
            d = np.linalg.norm(ply.positions[done] - self.drape.drape.nodes[done], axis=-1)
            return float(d.max()), float(d.mean())

    def conformed_fraction(self) -> float:
        """Fraction of the ply's nodes laid on the mold (tacked or in a wrinkle), 0 to 1.

        Raises:
            LayupError: The world emulates no ply.
        """
        with self.lock:
            return float(self._need_ply().conformed.mean())

    def _need_ply(self) -> EmulatedPly:
        if self.ply is None:
            raise LayupError("this world emulates no ply (WorldOptions(ply=False)): "
                             "build it with ply=True to measure the ply")  # fmt: skip
        return self.ply

    def grasp(self, gripper: str) -> int:
        """Close a gripper's fingers on the ply; return the number of nodes taken."""
        with self.lock:
            g = self.grippers[gripper]
            g.closed = True
            n = 0
            if self.ply is not None and g.mounted_on in self.arms:
                T_world_tcp = self.arms[g.mounted_on].T_world_tcp()
                n = self.ply.grasp(gripper, T_world_tcp, self.T_world_mold)
                if n:
                    self.ply.take_from_hand(gripper)
            g.holding = n > 0
            return n

    def load_ply(self) -> None:
        """The operator brings the ply into the cell (a world made with ``ply_at_start=False``).

        It arrives as the drape's start has it: the seed region tacked on the mold. Nothing
        happens if the ply is there already or the world emulates none.
        """
        with self.lock:
            if self.ply is None and self.options.ply:
                self.ply = self._make_ply()
                self._ply_key = None
                self._update_ply()

    def present_ply(self, gripper: str, nodes: np.ndarray, p_world: np.ndarray) -> None:
        """The operator holds ply nodes (k, 2) at world points (k, 3) for ``gripper`` to take.

        Loading a ply (paper Sec. 8.1): its edges are presented where the plan's first grasp
        takes them, and held there until that gripper closes on them.
        """
        with self.lock:
            if self.ply is None:
                return
            T = np.linalg.inv(self.T_world_mold)
            p_mold = np.asarray(p_world, float).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
            self.ply.present(gripper, nodes, p_mold)
            self._ply_key = None
            self._update_ply()

    def ply_snapshot(self) -> dict[str, np.ndarray]:
        """The emulated ply now: node ``positions`` (rows, cols, 3, mold frame) and ``tacked``."""
        with self.lock:
            if self.ply is None:
                return {"positions": np.zeros((0, 0, 3)), "tacked": np.zeros((0, 0), bool)}
            return {"positions": np.array(self.ply.positions), "tacked": self.ply.tacked.copy()}

    def press_wrinkles_by_hand(self) -> int:
        """A person presses every wrinkled ply node onto the mold; return how many.

        Ends any wrinkle fault; the nodes are tacked where the drape puts them.
        """
        with self.lock:
            self.faults.clear(flt.Wrinkle)
            if self.ply is None:
                return 0
            lifted = self.ply.wrinkled.copy()
            self.ply.end_wrinkle(lifted)
            self.ply.tacked |= lifted
            self.ply.wrinkled &= ~lifted
            self._ply_key = None
            return int(lifted.sum())

    def open_gripper(self, gripper: str) -> None:
        """Open a gripper's fingers (the tacky ply stays on them until the air jet)."""
        with self.lock:
            g = self.grippers[gripper]
            g.closed = g.holding = False
            if self.ply is not None:
                self.ply.open_fingers(gripper)

    def air_pulse(self, gripper: str, duration_s: float) -> int:
        """Blow the air jet for ``duration_s`` of emulator time; return nodes released."""
        with self.lock:
            g = self.grippers[gripper]
            g.air_pulses += 1
            n = self.ply.air_jet(gripper) if self.ply is not None else 0
            self.run(duration_s)
            return n

    def air_pulses(self, gripper: str) -> int:
        """How many air pulses the valve of ``gripper`` has made (what the device did)."""
        with self.lock:
            return self.grippers[gripper].air_pulses

    def arm_impedance(self, arm: str) -> tuple[list[float], float] | None:
        """The impedance ``arm``'s controller runs: ``(stiffness N/m (3,), contact force N)``.

        None while it tracks joint positions. What the emulated controller does, for checks
        that a driver's command reached it.
        """
        with self.lock:
            imp = self.arms[arm].impedance
            if imp is None:
                return None
            return [float(v) for v in imp.stiffness_n_m], float(imp.contact_force_n)

    # -- cameras ----------------------------------------------------------------------------

    def capture(self, camera: str) -> tuple[np.ndarray, float]:
        """Render one noisy depth frame: ``(depth_m float32 (H, W), stamp_s)``.

        Raises:
            CameraFailure: A dropout fault in "fail" mode is in force.
        """
        with self.lock:
            cam = self.cameras[camera]
            t = self.time_s
            cam.frames += 1
            drop = [f for f in self.faults.active(t, flt.CameraDropout) if f.camera == camera]
            k = cam.intrinsics
            if drop and drop[0].mode == "fail":
                raise CameraFailure(f"camera {camera!r}: frame lost (dropout fault)")
            if drop:
                return np.zeros((k.height, k.width), np.float32), t
            t0 = time.perf_counter()
            if self._worker is not None:
                # The worker applied the same seeded noise.
                out, t, _ = self._streamed_depth(cam)
            else:
                index = cam.frames
                for name, arm in self.arms.items():
                    self.renderer.sync_arm(name, arm.joint_state()[0])
                if self.ply is not None:
                    verts = self.ply.positions_world(self.T_world_mold)
                    self.renderer.sync_ply(verts, self.ply.faces())
                depth = self.renderer.depth(k, cam.T_world_camera)
                out = apply_noise(depth, self.options.noise, self._frame_rng(cam, index))
            self.render_time_s += time.perf_counter() - t0
            return out, t

    def picture(self, width: int = 480, height: int = 360) -> np.ndarray:
        """A colour picture of the cell for people (a run's video), uint8 (height, width, 3).

        Seen from a fixed viewpoint above a corner of the table, noiseless; it is not a
        camera of the cell and takes no emulated time.
        """
        if not isinstance(self.renderer, SceneRenderer):
            raise LayupError("pictures of the cell need the in-process renderer "
                             "(WorldOptions(render_worker=False))")  # fmt: skip
        if not (16 <= int(width) <= 1920 and 16 <= int(height) <= 1080):
            raise LayupError(f"a picture of {width} x {height} pixels; 16 to 1920 x 1080")
        width, height = int(width), int(height)
        f = 0.5 * width / np.tan(np.radians(PICTURE_HFOV_DEG) / 2)
        k = Pinhole(width, height, f, f, (width - 1) / 2, (height - 1) / 2)
        with self.lock:
            for name, arm in self.arms.items():
                self.renderer.sync_arm(name, arm.joint_state()[0])
            if self.ply is not None:
                self.renderer.sync_ply(self.ply.positions_world(self.T_world_mold),
                                       self.ply.faces())  # fmt: skip
            return self.renderer.picture(k, _look_at(PICTURE_EYE_M, PICTURE_TARGET_M))

    def worker_render_time(self) -> tuple[float, int, float] | None:
        """The render worker's ``(seconds, frames, cpu_seconds)`` so far, or None without one.

        Wall and processor time the worker spent on the frames collected so far.
        """
        if self._worker is None:
            return None
        w = self._worker
        return w.render_time_s, w.frames, w.render_cpu_s

    def ply_worker_time(self) -> tuple[float, int, float] | None:
        """``(wall_s, solves, cpu_s)`` of the ply worker's solves collected so far.

        None without a ply worker.
        """
        return None if self.ply is None else self.ply.worker_time()

    def _frame_rng(self, cam: CameraModel, index: int) -> np.random.Generator:
        return np.random.default_rng([self.options.seed, cam.index, index])

    def _ply_mesh(self) -> tuple | None:
        """The ply's vertices (and triangles, the first time) if changed since last sent."""
        if self.ply is None:
            return None
        verts = self.ply.positions_world(self.T_world_mold)
        if self._ply_sent is not None and np.array_equal(verts, self._ply_sent):
            return None
        # The triangles never change: the worker keeps them from the first frame.
        ply = (verts, self.ply.faces() if self._ply_sent is None else None)
        self._ply_sent = verts
        return ply

    def _trigger_frames(self, fresh: CameraModel | None = None) -> None:
        """Hand the present scene to the render worker, one frame per streaming camera.

        A camera streams while it is read: from a capture until two periods after it.
        Frames nobody reads would queue up in the worker (it renders them in order) and
        delay the next reader by as many frames. ``fresh`` is a camera that needs a frame
        now whatever its clock says.

        While the ply worker settles an update, the frame's arm poses are taken now and the
        request waits for the solve (sent from :meth:`step` when it is in, or when the frame
        is read, or before the next solve or a mold move, whichever comes first): the frame
        shows the ply an in-process ply would show, and the physics loop does not wait for
        the solve.
        """
        # Frames stay on the camera's clock (multiples of its period) whatever triggered them.
        self._next_frame_step = (self.steps // self._frame_every + 1) * self._frame_every
        now = self.time_s
        cams = [c for c in self.cameras.values() if c is fresh or now <= c.read_until_s + 1e-9]
        if not cams:
            return
        t0 = time.perf_counter()
        self._frame_index += 1
        arm_q = {name: arm.joint_state()[0] for name, arm in self.arms.items()}
        for cam in cams:
            cam.stream.append((self._frame_index, now))
            del cam.stream[:-3]
        self._deferred.append((cams, self._frame_index, arm_q))
        if self.ply is None or not self.ply.settling:
            self._send_deferred()
        self._worker.poll()
        self._worker.discard({(c.name, i) for c in self.cameras.values() for i, _ in c.stream})
        self.render_time_s += time.perf_counter() - t0

    def _send_deferred(self) -> None:
        """Send the frame requests taken so far (waiting for the ply's solve if needed)."""
        while self._deferred:
            cams, index, arm_q = self._deferred.pop(0)
            ply = self._ply_mesh()
            for cam in cams:
                self._worker.request((cam.name, index), cam.intrinsics, cam.T_world_camera,
                                     arm_q, ply, self.options.noise,
                                     [self.options.seed, cam.index, index])  # fmt: skip
                ply = None

    def _streamed_depth(self, cam: CameraModel) -> tuple[np.ndarray, float, int]:
        """The newest frame at least one period old (else the oldest still current one)."""
        period = self._frame_every * self.dt_s
        now = self.time_s
        cam.read_until_s = now + 2 * period
        current = [(i, t) for i, t in cam.stream if t >= now - 2 * period - 1e-9]
        if not current:
            # Not streaming (never read, or not for a while): take a frame now, wait for it.
            self._trigger_frames(fresh=cam)
            current = [cam.stream[-1]]
        old = [(i, t) for i, t in current if t <= now - period + 1e-9]
        index, stamp = old[-1] if old else current[0]
        self._send_deferred()
        depth = self._worker.result((cam.name, index))
        return depth, stamp, index


def _job(source: str) -> Job:
    """The job of ``source``: ``builtin:NAME`` or a job file's path."""
    if source.startswith("builtin:"):
        return builtin_job(source.split(":", 1)[1])
    return load_job(source)


@functools.lru_cache(maxsize=8)
def _job_drape(source: str) -> tuple[Job, Mold, DrapeResult]:
    """A job (``builtin:NAME`` or a file), its mold and drape, once per process (read-only)."""
    job = _job(source)
    mold, drape = drape_job(job)
    return job, mold, drape


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The optical frame (x right, y down, z forward) at ``eye`` looking at ``target``, 4x4."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    return T


def _pose(T: np.ndarray) -> tuple[list[float], list[float]]:
    from scipy.spatial.transform import Rotation

    return T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist()
