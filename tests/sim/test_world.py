"""The emulated cell: mold pose, depth camera geometry and noise, impedance pressing, the ply
following grippers, fault injection and determinism."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pytest
from conftest import yaw_pose

from sim import faults as flt
from sim.arm import Impedance
from sim.camera import DepthNoise, Pinhole
from sim.world import CameraFailure, World, WorldOptions

K = Pinhole(640, 480, 502.6, 502.6, 319.5, 239.5)
K_HALF = Pinhole(320, 240, 251.3, 251.3, 159.5, 119.5)


def down_camera(x: float, y: float, z: float, tilt_deg: float = 0.0) -> np.ndarray:
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    a = np.radians(tilt_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    T[:3, :3] = Rx @ T[:3, :3]
    T[:3, 3] = (x, y, z)
    return T


def backproject(depth, k, T):
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(float)
    p = np.column_stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z])
    return p @ T[:3, :3].T + T[:3, 3]


@pytest.fixture(scope="module")
def quiet_world():
    w = World(WorldOptions(ply=False, noise=DepthNoise(sigma_rel=0.0, dropout=0.0)))
    yield w
    w.close()


def test_mold_sits_at_its_pose():
    T = yaw_pose(0.1, -0.05, 30.0)
    with World(WorldOptions(ply=False, T_world_mold=T)) as w:
        pos, quat = pb.getBasePositionAndOrientation(w.mold_body, physicsClientId=w.client)
        np.testing.assert_allclose(pos, T[:3, 3], atol=1e-9)
        R = np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-7)
        # A ray down through the mold's top lands on it at its height, not on the table.
        top = w.mold.height(np.zeros((1, 2)))[0]
        hit = pb.rayTest([0.1, -0.05, 1.0], [0.1, -0.05, -0.1], physicsClientId=w.client)[0]
        assert hit[0] == w.mold_body
        assert hit[3][2] == pytest.approx(top, abs=2e-3)


@pytest.mark.parametrize("tilt_deg", [0.0, 20.0])
def test_camera_recovers_a_known_plane(quiet_world, tilt_deg):
    # Look at a patch of table well away from the mold: the points must lie on z = 0.
    T = down_camera(0.55, -0.4, 0.9, tilt_deg)
    quiet_world.add_camera(f"plane{tilt_deg}", T, K)
    depth, _ = quiet_world.capture(f"plane{tilt_deg}")
    pts = backproject(depth, K, T)
    assert len(pts) > 0.9 * K.width * K.height
    on_table = pts[np.linalg.norm(pts[:, :2] - [0.55, -0.4], axis=1) < 0.15]
    A = np.column_stack([on_table[:, :2], np.ones(len(on_table))])
    coef, *_ = np.linalg.lstsq(A, on_table[:, 2], rcond=None)
    assert np.abs(coef[:2]).max() < 1e-3  # slope
    assert abs(coef[2]) < 1e-3  # height, m
    assert np.abs(on_table[:, 2]).max() < 3e-3


def test_camera_sees_the_mold_top(quiet_world):
    T = down_camera(0.0, 0.0, 1.4)
    quiet_world.add_camera("top", T, K)
    depth, _ = quiet_world.capture("top")
    top = quiet_world.mold.height(np.zeros((1, 2)))[0]
    assert depth[240, 320] == pytest.approx(1.4 - top, abs=2e-3)


def test_the_mold_is_imaged_where_the_pinhole_model_puts_it(quiet_world):
    # Mold D is symmetric about the origin: the back-projected points of its top must centre
    # on it. A renderer half a pixel off the pinhole model shifts them by 1.4 mm per axis.
    T = down_camera(0.0, 0.0, 1.4)
    quiet_world.add_camera("centre", T, K)
    depth, _ = quiet_world.capture("centre")
    pts = backproject(depth, K, T)
    top = pts[pts[:, 2] > 0.005]
    fp = quiet_world.mold.footprint
    assert len(top) > 5000
    np.testing.assert_allclose(top[:, :2].mean(axis=0), 0.0, atol=2e-4)
    # And its edges where the footprint's are, to a pixel's footprint (2.8 mm here).
    assert top[:, 0].min() == pytest.approx(fp.u_min, abs=2.8e-3)
    assert top[:, 0].max() == pytest.approx(fp.u_max, abs=2.8e-3)


def test_noise_and_dropouts_are_seeded():
    frames = []
    for seed in (3, 3, 4):
        with World(WorldOptions(ply=False, seed=seed)) as w:
            w.add_camera("c", down_camera(0.0, 0.0, 1.4), K)
            frames.append(w.capture("c")[0])
    np.testing.assert_array_equal(frames[0], frames[1])
    assert not np.array_equal(frames[0], frames[2])
    missing = (frames[0] == 0).mean()
    assert 0.005 < missing < 0.02  # the 1 % dropout rate


def test_heater_first_order_lag():
    with World(WorldOptions(ply=False, heater_time_constant_s=1.0)) as w:
        h = w.add_heater("h")
        h.set_setpoint(w.time_s, 45.0)
        h.enable(w.time_s, True)
        w.run(1.0)
        expected = 45.0 + (21.0 - 45.0) * np.exp(-1.0)
        assert h.temperature_c(w.time_s) == pytest.approx(expected, abs=0.05)


@pytest.mark.slow
def test_impedance_presses_with_the_commanded_force():
    from plans.robot.ik import ConstrainedIk, IkTarget
    from plans.robot.model import Iiwa14

    with World(WorldOptions(ply=False)) as w:
        T_wr = yaw_pose(0.0, -0.6, 90)
        arm = w.add_arm("drape", T_wr, "roller")
        xy = np.array([[0.0, -0.03]])
        top, n = w.mold.height(xy)[0], w.mold.normal(xy)[0]
        # The roller presses along -n with its axle across the slope (along world x).
        z = -n
        y = np.array([1.0, 0.0, 0.0]) - z[0] * z
        y /= np.linalg.norm(y)
        T_target = np.eye(4)
        T_target[:3, :3] = np.column_stack([np.cross(y, z), y, z])
        T_target[:3, 3] = (0.0, -0.03, top)
        ik = ConstrainedIk(Iiwa14(payload=arm.tool.roller.payload))
        target = IkTarget(np.linalg.inv(T_wr) @ T_target, arm.T_flange_tcp)
        res = ik.solve(target, arm.joint_state()[0])
        assert res.success
        lifted = T_target.copy()
        lifted[:3, 3] += 0.02 * n
        res_up = ik.solve(IkTarget(np.linalg.inv(T_wr) @ lifted, arm.T_flange_tcp), res.q)
        arm.reset(res_up.q)
        arm.set_impedance(Impedance(np.array([3000.0, 3000.0, 2000.0]), 20.0))
        from sim.trajectory import sample_hermite

        q_ref, qd_ref = sample_hermite([0.0, 1.0], [res_up.q, res.q], np.zeros((2, 7)), w.dt_s)
        arm.follow(q_ref, qd_ref)
        w.run(1.5)
        forces = []
        for _ in range(50):
            w.step(10)
            forces.append(w.roller_force_n("drape"))
        assert np.mean(forces) == pytest.approx(20.0, abs=2.0)
        assert np.std(forces) < 1.0
        # No ringing from one step to the next (explicit damping of the light wrist roll
        # made the force alternate by about 3.4 N at 500 Hz).
        every_step = []
        for _ in range(200):
            w.step(1)
            every_step.append(w.roller_force_n("drape"))
        assert np.abs(np.diff(every_step)).mean() < 0.3


def _rest_move_spike_press(sleep: bool) -> list[np.ndarray]:
    """Joint states after resting, a move, a force spike and impedance."""
    from sim.trajectory import sample_hermite

    states = []
    with World(WorldOptions(ply=False, sleep_at_rest=sleep)) as w:
        arm = w.add_arm("a", yaw_pose(0.7, 0.55, -140), "gripper")

        def rest(seconds: float) -> None:
            w.run(seconds)
            states.append(arm.joint_state()[0])

        rest(2.5)  # still for longer than Bullet's 2 s: asleep if it may sleep
        rest(0.5)
        assert np.abs(arm.applied_torques()).max() > 1.0  # asleep, it still holds itself up
        q0 = states[-1]
        q1 = q0 + np.array([0.2, 0, 0, 0, 0, 0, 0])
        # A trajectory wakes it (Bullet alone would not wake it for new motor targets).
        q_ref, qd_ref = sample_hermite([0.0, 0.5], [q0, q1], np.zeros((2, 7)), w.dt_s)
        arm.follow(q_ref, qd_ref)
        rest(1.0)
        assert states[-1][0] == pytest.approx(q1[0], abs=2e-3)
        rest(2.5)
        # A force spike wakes it.
        w.inject(flt.ForceSpike("a", (0.0, 0.0, 300.0), 0.1))
        rest(0.1)
        # Impedance mode never sleeps: its torques change every step.
        arm.set_impedance(Impedance(np.full(3, 2000.0), 0.0))
        rest(3.0)
        w.inject(flt.ForceSpike("a", (0.0, 0.0, 30.0), 0.05))
        rest(0.05)
    return states


def test_resting_arms_may_sleep_and_sleeping_changes_nothing():
    awake = _rest_move_spike_press(sleep=False)
    asleep = _rest_move_spike_press(sleep=True)
    for a, b in zip(awake, asleep, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-6)
    # The spike moved the arm (it was woken), and so did impedance under the second spike.
    assert np.abs(asleep[4] - asleep[3]).max() > 1e-7
    assert np.abs(asleep[6] - asleep[5]).max() > 1e-5
    # What sleeping saves is measured by `layup bench sim` (its all_awake column), not here:
    # a timing ratio in a unit test failed under the parallel suite's load.


@pytest.fixture(params=[False, True], ids=["ply_in_process", "ply_worker"])
def ply_world(request):
    w = World(WorldOptions(ply_contact=False, ply_worker=request.param))
    w.add_arm("grasp", yaw_pose(-0.7, 0.55, -40), "gripper")
    w.add_gripper("g", "grasp")
    yield w
    w.close()
    if request.param:
        assert w.ply._settle._proc.poll() is not None  # the world took its worker down


def _put_grasp_point_at_fingers(w):
    ply = w.ply
    T_mold_tcp = np.linalg.inv(w.T_world_mold) @ w.arms["grasp"].T_world_tcp()
    nodes = ply.grasp_pairs[0]
    ply.positions[nodes[:, 0], nodes[:, 1]] = T_mold_tcp[:3, 3]
    return nodes


def test_gripped_nodes_follow_the_fingers_and_the_air_jet_releases_them(ply_world):
    w = ply_world
    nodes = _put_grasp_point_at_fingers(w)
    assert w.grasp("g") == 2
    arm = w.arms["grasp"]
    q = arm.joint_state()[0]
    arm.reset(q + np.array([0.15, -0.1, 0, 0.1, 0, 0, 0]))
    w.run(0.1)
    tcp = arm.T_world_tcp()[:3, 3]
    held = w.ply.positions_world(w.T_world_mold).reshape(*w.ply.shape, 3)[nodes[:, 0], nodes[:, 1]]
    np.testing.assert_allclose(held, np.repeat(tcp[None], 2, 0), atol=1e-6)
    # Opened fingers still carry the tacky ply ...
    w.open_gripper("g")
    arm.reset(q)
    w.run(0.1)
    assert len(w.ply.held_nodes("g")) == 2
    tcp = arm.T_world_tcp()[:3, 3]
    held = w.ply.positions_world(w.T_world_mold).reshape(*w.ply.shape, 3)[nodes[:, 0], nodes[:, 1]]
    np.testing.assert_allclose(held, np.repeat(tcp[None], 2, 0), atol=1e-6)
    # ... until the air jet blows it off; then the ply settles away from the fingers.
    assert w.air_pulse("g", 0.1) == 2
    arm.reset(q + np.array([0.15, -0.1, 0, 0.1, 0, 0, 0]))
    w.run(0.2)
    tcp = arm.T_world_tcp()[:3, 3]
    after = w.ply.positions_world(w.T_world_mold).reshape(*w.ply.shape, 3)[nodes[:, 0], nodes[:, 1]]
    assert np.linalg.norm(after - tcp, axis=1).min() > 0.02


def test_grasp_slip_fault_releases_the_ply(ply_world):
    w = ply_world
    _put_grasp_point_at_fingers(w)
    assert w.grasp("g") == 2
    w.inject(flt.GraspSlip("g"))
    assert len(w.ply.held_nodes("g")) == 0
    assert not w.grippers["g"].holding


def test_material_mismatch_changes_the_emulated_ply():
    from sim.ply import MaterialMismatch

    sag = []
    for scale in (1.0, 0.05):
        with World(WorldOptions(ply_contact=False,
                                mismatch=MaterialMismatch(bending_scale=scale))) as w:  # fmt: skip
            sag.append(w.ply.positions[..., 2].min())
    assert sag[1] < sag[0] - 1e-3  # a floppier ply droops further


def test_mold_misplacement_moves_the_emulated_mold():
    with World(WorldOptions(ply=False)) as w:
        fault = flt.MoldMisplacement(dx_m=0.01, dy_m=-0.005, dyaw_rad=0.02)
        w.inject(fault, at_s=0.05)
        w.run(0.02)
        np.testing.assert_allclose(w.T_world_mold, np.eye(4))
        w.run(0.05)
        np.testing.assert_allclose(w.T_world_mold, fault.offset(), atol=1e-12)
        pos, _ = pb.getBasePositionAndOrientation(w.mold_body, physicsClientId=w.client)
        np.testing.assert_allclose(pos, [0.01, -0.005, 0.0], atol=1e-9)


def test_force_spike_pushes_the_tool_for_its_duration():
    with World(WorldOptions(ply=False)) as w:
        arm = w.add_arm("a", yaw_pose(0.0, -0.75, 90), "roller")
        # Under impedance (as when draping) the tool yields to the spike: 30 N on 2000 N/m.
        arm.set_impedance(Impedance(np.full(3, 2000.0), 0.0))
        w.run(0.5)
        p0 = arm.T_world_tcp()[:3, 3]
        w.inject(flt.ForceSpike("a", (0.0, 0.0, 30.0), 0.2))
        assert w.external_tool_force("a")[2] == 30.0
        w.run(0.15)
        assert arm.T_world_tcp()[2, 3] - p0[2] > 3e-3
        w.run(0.2)
        assert not w.external_tool_force("a").any()


def test_camera_dropout_fails_or_empties_frames(quiet_world):
    quiet_world.add_camera("drop", down_camera(0.0, 0.0, 1.4), K)
    quiet_world.inject(flt.CameraDropout("drop", 0.1, "empty"))
    depth, _ = quiet_world.capture("drop")
    assert not depth.any()
    quiet_world.run(0.11)
    assert quiet_world.capture("drop")[0].any()
    quiet_world.inject(flt.CameraDropout("drop", 0.1, "fail"))
    with pytest.raises(CameraFailure):
        quiet_world.capture("drop")


def test_device_timeout_silences_for_its_duration(quiet_world):
    quiet_world.inject(flt.DeviceTimeout("heater", 0.1))
    assert quiet_world.timed_out("heater") and not quiet_world.timed_out("camera")
    quiet_world.run(0.11)
    assert not quiet_world.timed_out("heater")


def test_random_fault_schedule_is_seeded():
    a = flt.random_schedule(7, 10.0, ["a"], ["g"], ["c"], ["h"], n=6)
    b = flt.random_schedule(7, 10.0, ["a"], ["g"], ["c"], ["h"], n=6)
    c = flt.random_schedule(8, 10.0, ["a"], ["g"], ["c"], ["h"], n=6)
    assert a == b and a != c


def test_same_seed_same_run():
    runs = []
    for _ in range(2):
        with World(WorldOptions(ply=False, seed=5)) as w:
            arm = w.add_arm("a", yaw_pose(0.0, -0.75, 90), "roller")
            from sim.trajectory import sample_hermite

            q0 = arm.joint_state()[0]
            q_ref, qd_ref = sample_hermite([0, 0.5], [q0, q0 + 0.1], np.zeros((2, 7)), w.dt_s)
            arm.follow(q_ref, qd_ref)
            w.run(0.6)
            w.add_camera("c", down_camera(0.0, 0.0, 1.4), K)
            runs.append((arm.joint_state()[0], w.capture("c")[0]))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


@pytest.mark.slow
def test_render_worker_streams_the_same_frames_one_period_late():
    noise = DepthNoise(sigma_rel=0.0, dropout=0.0)
    frames = {}
    for worker in (False, True):
        with World(WorldOptions(ply=False, noise=noise, render_worker=worker,
                                camera_hz=5.0)) as w:  # fmt: skip
            arm = w.add_arm("a", yaw_pose(0.7, 0.55, -140), "gripper")
            w.add_camera("c", down_camera(0.0, 0.0, 1.4), K)
            from sim.trajectory import sample_hermite

            q0 = arm.joint_state()[0]
            q_ref, qd_ref = sample_hermite([0, 1.0], [q0, q0 + 0.3], np.zeros((2, 7)), w.dt_s)
            arm.follow(q_ref, qd_ref)
            if worker:
                # The first capture starts the stream (a frame of the present scene) ...
                assert w.capture("c")[1] == 0.0
                w.run(0.2)
                assert w.capture("c")[1] == 0.0  # ... one period late from then on
                w.run(0.2)
                frames[worker] = w.capture("c")  # at 0.4 s: the frame taken at 0.2 s ...
            else:
                w.run(0.2)
                frames[worker] = w.capture("c")
    (d0, t0), (d1, t1) = frames[False], frames[True]
    assert t1 == pytest.approx(0.2) and t0 == pytest.approx(0.2)
    np.testing.assert_allclose(d1, d0, atol=1e-5)  # ... and it is the same picture


@pytest.mark.slow
def test_render_worker_renders_only_while_the_camera_is_read():
    with World(WorldOptions(ply=False, render_worker=True, camera_hz=5.0)) as w:
        w.add_camera("c", down_camera(0.0, 0.0, 1.4), K)
        w.run(2.0)  # nobody reads: nothing is rendered
        assert w.worker_render_time()[1] == 0
        _, stamp = w.capture("c")
        assert stamp == pytest.approx(2.0)  # a frame of the present scene
        for _ in range(3):
            w.run(0.2)
            w.capture("c")
        w.run(2.0)  # the stream stops two periods after the last read
        w.capture("c")
        assert w.worker_render_time()[1] <= 4 + 2 + 1


@pytest.mark.parametrize("k", [K, Pinhole(424, 240, 332.8, 332.8, 211.5, 119.5)])
def test_layered_rendering_gives_the_same_picture(k):
    # Per-body layers, kept while still and cropped to their box in the image, against all
    # moving bodies rendered over the whole image.
    from sim.render import SceneRenderer
    from sim.urdf import ToolSpec

    rng = np.random.default_rng(1)
    cam = down_camera(0.0, 0.0, 1.4)
    arms = {"d": (yaw_pose(0, -0.75, 90), "roller"), "l": (yaw_pose(-0.7, 0.55, -40), "gripper"),
            "r": (yaw_pose(0.7, 0.55, -140), "gripper")}  # fmt: skip
    gx, gy = np.meshgrid(np.linspace(-0.15, 0.15, 9), np.linspace(-0.15, 0.15, 9))
    verts = np.column_stack([gx.ravel(), gy.ravel(), 0.06 + 0.01 * np.sin(20 * gx.ravel())])
    idx = np.arange(81).reshape(9, 9)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tri = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    faces = np.concatenate([tri, tri[:, ::-1]])
    renderers = [SceneRenderer(layers=False), SceneRenderer(layers=True)]
    try:
        for r in renderers:
            r.add_static_box("table", np.array([1.2, 1.2, 0.02]), np.eye(4))
            for name, (T, tool) in arms.items():
                r.add_arm(name, ToolSpec(tool), T)
        q_park = np.array([0, 0.35, 0, -1.7, 0, 1.1, 0])
        for frame in range(3):
            qs = {n: q_park + rng.normal(0, 0.3, 7) for n in arms} if frame < 2 else {"d": q_park}
            pics = []
            for r in renderers:
                for n, q in qs.items():
                    r.sync_arm(n, q)
                r.sync_ply(verts + [0, 0, 0.002 * frame], faces)
                pics.append(r.depth(k, cam))
            full, layered = (np.where(np.isfinite(p), p, -1.0) for p in pics)
            # The same to float rounding: a pixel sampled on a triangle's edge may interpolate
            # its depth a few tens of micrometres differently in a cropped image.
            diff = np.abs(layered - full)
            assert diff.max() < 1e-4 and (diff > 1e-5).mean() < 1e-4
    finally:
        for r in renderers:
            r.close()


def test_render_worker_frames_travel_through_slots_it_removes():
    import os

    from sim.camera import Pinhole
    from sim.render_worker import RenderWorker

    worker = RenderWorker()
    try:
        worker.call("add_static_box", "table", np.array([1.0, 1.0, 0.02]), np.eye(4))
        k = Pinhole(64, 48, 50.0, 50.0, 31.5, 23.5)
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down
        T[2, 3] = 1.0
        for i in range(3):
            worker.request(("c", i), k, T, {}, None)
        frames = [worker.result(("c", i)) for i in range(3)]
        paths = [s.path for s in worker._slots]
        assert all(os.path.exists(p) for p in paths) and len(paths) <= 3
        for d in frames:
            assert d.shape == (48, 64) and d.dtype == np.float32
            np.testing.assert_allclose(d[24, 32], 0.98, atol=1e-3)  # table top 2 cm below z=1
    finally:
        worker.close()
        worker.close()  # idempotent
    assert not any(os.path.exists(p) for p in paths)


@pytest.mark.slow
def test_ply_worker_and_render_worker_stream_the_frames_of_an_in_process_ply():
    from sim.trajectory import sample_hermite

    noise = DepthNoise(sigma_rel=0.0, dropout=0.0)
    runs = {}
    for workers in (False, True):
        with World(WorldOptions(ply_contact=False, noise=noise, render_worker=workers,
                                ply_worker=workers, camera_hz=5.0)) as w:  # fmt: skip
            arm = w.add_arm("grasp", yaw_pose(-0.7, 0.55, -40), "gripper")
            w.add_gripper("g", "grasp")
            w.add_camera("c", down_camera(0.0, 0.0, 1.4), K_HALF)
            _put_grasp_point_at_fingers(w)
            assert w.grasp("g") == 2
            q0 = arm.joint_state()[0]
            lift = np.array([0.0, -0.25, 0.0, 0.25, 0.0, 0.0, 0.0])
            q_ref, qd_ref = sample_hermite([0, 1.0], [q0, q0 + lift], np.zeros((2, 7)), w.dt_s)
            arm.follow(q_ref, qd_ref)  # the held corner moves: the ply settles every update
            frames = {}
            if workers:
                w.capture("c")  # starts the stream; from then on frames come a period late
            for _ in range(5):
                w.run(0.2)
                depth, stamp = w.capture("c")
                frames[round(stamp, 3)] = depth
            runs[workers] = (frames, w.ply.positions.copy())
    (inline, p0), (streamed, p1) = runs[False], runs[True]
    np.testing.assert_array_equal(p0, p1)
    # Each streamed frame is the in-loop frame of its time: the ply the in-process world
    # showed then, though the worker's solve may still have been running when it was taken.
    common = sorted(set(inline) & set(streamed))
    assert common == [0.2, 0.4, 0.6, 0.8]
    for t in common:
        np.testing.assert_allclose(streamed[t], inline[t], atol=1e-5)
    assert np.abs(inline[0.8] - inline[0.2]).max() > 0.01  # the lifted ply shows in them


def test_a_ply_loaded_after_the_setup_phase_is_not_there_before():
    with World(WorldOptions(ply_at_start=False)) as w:
        assert w.ply is None
        assert w.ply_snapshot()["positions"].size == 0
        w.run(0.02)
        w.load_ply()
        snap = w.ply_snapshot()
        assert snap["positions"].ndim == 3 and snap["tacked"].any()
        w.load_ply()  # a second load changes nothing
        np.testing.assert_array_equal(w.ply_snapshot()["tacked"], snap["tacked"])


def test_the_emulated_ply_is_the_job_s_not_the_built_in_one(tmp_path):
    job = tmp_path / "small.yaml"
    job.write_text("mold: {builtin: D}\nply: {width_mm: 150, length_mm: 150, link_mm: 15}\n"
                   "expert: {stages: 3}\n")  # fmt: skip
    with World(WorldOptions(mold="D", job=str(job))) as w:
        assert w.ply_snapshot()["positions"].shape[:2] == (11, 11)
        assert w.job.ply.link_m == pytest.approx(0.015)
    with World(WorldOptions(mold="D")) as w:
        assert w.ply_snapshot()["positions"].shape[:2] != (11, 11)
