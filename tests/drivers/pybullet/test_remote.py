"""The emulated cell in its own process: HAL contracts over the socket, resume after kill -9."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from camera_contract import CameraContract
from gripper_contract import GripperContract
from heater_contract import HeaterContract
from robot_contract import RobotContract, cosine_move

from cell import emulated
from cell.config import load_config
from cell.emulated import (
    EmulatorError,
    EmulatorNotRunning,
    EmulatorSpec,
    connect,
    launch,
)
from cell.hal import (
    DeviceTimeout,
    GripState,
    HalError,
    ImpedanceCommand,
    InvalidValue,
    MotionStatus,
    State,
)
from drivers.pybullet.remote import (
    RemoteCamera,
    RemoteGripper,
    RemoteHeater,
    RemoteRobot,
    remote_cell,
)
from sim import faults as flt
from sim.world import WorldOptions

ROOT = Path(__file__).resolve().parents[3]
CONFIG = ROOT / "configs" / "sim.yaml"


@pytest.fixture(scope="module")
def config():
    return load_config(CONFIG)


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """One emulated cell (with its ply) for the module, in a process of its own."""
    handle = launch(EmulatorSpec(str(CONFIG), WorldOptions(), linger_s=60.0),
                    tmp_path_factory.mktemp("emulated"))  # fmt: skip
    yield handle
    handle.shutdown()


# -- the HAL contracts, through the socket --------------------------------------------------


class TestRemoteRobot(RobotContract):
    # A PD-tracked emulated arm ends within its in-position window, not at the exact sample.
    position_tolerance_rad = 1e-3

    @pytest.fixture
    def make_robot(self, cell, config):
        self.clock = cell.clock()
        spec = config.devices["drape_robot"]

        def make(limits=None):
            return RemoteRobot("drape_robot", limits=limits or spec.limits,
                               connection=cell.connection)  # fmt: skip

        return make

    def let_time_pass(self, robot, seconds):
        self.clock.sleep(seconds)

    @pytest.fixture
    def controller_impedance(self, cell):
        return lambda robot: cell.emulator.call("arm_impedance", "drape_robot")


class TestRemoteGripper(GripperContract):
    @pytest.fixture
    def make_gripper(self, cell, config):
        limits = config.devices["gripper_left"].limits
        return lambda: RemoteGripper("gripper_left", limits=limits, connection=cell.connection)

    @pytest.fixture
    def place_object(self, cell):
        emu = cell.emulator

        def place(gripper, present):
            emu.inject(flt.GraspSlip(gripper.name))
            if not present:
                emu.inject(flt.MoldMisplacement())
                return
            # Bring the mold (and the ply on it) up to the fingers: a planned grasp point
            # 18 mm beyond the fingertips along their approach axis, within their 25 mm
            # reach while the mold stays clear of them. The nominal mold pose is the identity.
            ply = emu.ply_state()
            pair = ply["grasp_pairs"][8]
            p_mold = ply["positions"][pair[:, 0], pair[:, 1]].mean(axis=0)
            T_tcp = emu.T_world_tcp("grasp_robot_left")
            target = T_tcp[:3, 3] + 0.018 * T_tcp[:3, 2]
            emu.inject(flt.MoldMisplacement(*(target - p_mold)))

        yield place
        emu.inject(flt.GraspSlip("gripper_left"))
        emu.inject(flt.MoldMisplacement())

    @pytest.fixture
    def pulses_made(self, cell):
        return lambda gripper: cell.emulator.call("air_pulses", "gripper_left")


class TestRemoteHeater(HeaterContract):
    # Lockstep: the air warms only while someone sleeps on the clock (tau = 1.5 s).
    settle_time_s = 10.0
    time_step_s = 0.1

    @pytest.fixture
    def let_time_pass(self, cell):
        return cell.clock().sleep

    @pytest.fixture
    def make_heater(self, cell, config):
        limits = config.devices["heater"].limits
        return lambda: RemoteHeater("heater", limits=limits, connection=cell.connection)


class TestRemoteCamera(CameraContract):
    @pytest.fixture
    def make_camera(self, cell, config):
        spec = config.devices["camera"]
        return lambda: RemoteCamera("camera", intrinsics=spec.intrinsics,
                                    T_world_camera=spec.T_world_device,
                                    connection=cell.connection)  # fmt: skip


# -- the remote cell -----------------------------------------------------------------------


def test_remote_cell_has_every_device_with_its_configured_limits(cell, config):
    devices = remote_cell(config, cell)
    kinds = {n: type(d) for n, d in devices.items()}
    assert kinds == {
        "drape_robot": RemoteRobot, "grasp_robot_left": RemoteRobot,
        "grasp_robot_right": RemoteRobot, "gripper_left": RemoteGripper,
        "gripper_right": RemoteGripper, "heater": RemoteHeater, "camera": RemoteCamera,
    }  # fmt: skip
    for name, d in devices.items():
        assert d.state is State.UNCONFIGURED
        assert d.remote_name == name
        if config.devices[name].limits is not None:
            assert d.limits is config.devices[name].limits
    cam = config.devices["camera"]
    assert devices["camera"].intrinsics == cam.intrinsics
    np.testing.assert_array_equal(devices["camera"].T_world_camera, cam.T_world_device)
    assert cell.ping()["devices"] == {n: s.kind for n, s in config.devices.items()}


def test_the_world_moves_only_while_someone_waits(cell, config):
    robot = RemoteRobot("grasp_robot_right", limits=config.devices["grasp_robot_right"].limits,
                        connection=cell.connection)  # fmt: skip
    with robot:
        q0 = robot.joint_state().positions_rad
        t0 = cell.emulator.time_s()
        robot.start(cosine_move(q0, np.full(7, 0.1), 1.0))
        time.sleep(0.2)  # wall time: nothing advances the emulator
        assert cell.emulator.time_s() == t0
        np.testing.assert_array_equal(robot.joint_state().positions_rad, q0)
        assert robot.motion_status() is MotionStatus.RUNNING
        assert robot.wait() is MotionStatus.DONE
        assert cell.clock().now_s() >= t0 + 1.0 - 1e-9


def test_stop_from_another_thread_cuts_a_wait_short(cell, config):
    robot = RemoteRobot("grasp_robot_right", limits=config.devices["grasp_robot_right"].limits,
                        connection=cell.connection)  # fmt: skip
    with robot:
        q0 = robot.joint_state().positions_rad
        t0 = cell.emulator.time_s()
        robot.start(cosine_move(q0, np.full(7, 0.3), 6.0))
        result = {}
        waiter = threading.Thread(target=lambda: result.update(status=robot.wait()))
        waiter.start()
        time.sleep(0.05)
        robot.stop()
        waiter.join(timeout=60)
        assert result["status"] is MotionStatus.STOPPED
        assert cell.emulator.time_s() - t0 < 5.0  # it did not wait for the motion's end
        robot.execute(cosine_move(robot.joint_state().positions_rad, np.full(7, -0.05), 1.0))


def test_a_device_timeout_over_there_puts_the_client_in_error(cell, config):
    heater = RemoteHeater("heater", limits=config.devices["heater"].limits,
                          connection=cell.connection)  # fmt: skip
    with heater:
        cell.emulator.inject(flt.DeviceTimeout("heater", 0.05))
        with pytest.raises(DeviceTimeout, match="did not answer"):
            heater.temperature_c()
        assert heater.state is State.ERROR
        assert cell.connection.call("heater", "state") is State.ERROR
        cell.clock().sleep(0.06)
        heater.recover()
        assert cell.connection.call("heater", "state") is State.INACTIVE
        assert heater.temperature_c() > 0


def test_a_new_client_sees_the_impedance_mode_the_arm_is_in(cell, config):
    limits = config.devices["grasp_robot_right"].limits

    def robot():
        r = RemoteRobot("grasp_robot_right", limits=limits, connection=cell.connection)
        r.configure()
        return r

    first = robot()
    first.activate()
    cmd = ImpedanceCommand([2000.0, 2000.0, 1500.0], 0.0)  # no force: it holds where it is
    first.set_impedance(cmd)
    second = robot()
    np.testing.assert_array_equal(second.impedance.stiffness_n_m, cmd.stiffness_n_m)
    assert second.impedance.contact_force_n == 0.0
    second.activate()
    second.set_impedance(None)
    assert robot().impedance is None
    second.close()


def test_a_device_left_in_error_is_adopted_in_error_and_recovers(cell, config):
    limits = config.devices["gripper_right"].limits
    first = RemoteGripper("gripper_right", limits=limits, connection=cell.connection)
    first.configure()
    first.activate()
    cell.emulator.inject(flt.DeviceTimeout("gripper_right", 0.05))
    with pytest.raises(DeviceTimeout):
        first.grip_state()
    # Its client goes away without a word; the next one finds the gripper in error.
    second = RemoteGripper("gripper_right", limits=limits, connection=cell.connection)
    second.configure()
    with pytest.raises(DeviceTimeout, match="gripper 'gripper_right' did not answer"):
        second.activate()
    assert second.state is State.ERROR
    cell.clock().sleep(0.06)
    second.recover()
    second.activate()
    assert second.grip_state() is GripState.OPEN
    second.close()


def test_a_robot_silenced_mid_motion_fails_its_wait_and_recovers(cell, config):
    robot = RemoteRobot("grasp_robot_right", limits=config.devices["grasp_robot_right"].limits,
                        connection=cell.connection)  # fmt: skip
    with robot:
        q0 = robot.joint_state().positions_rad
        emu = cell.emulator
        emu.inject(flt.DeviceTimeout("grasp_robot_right"), at_s=emu.time_s() + 0.2)
        with pytest.raises(DeviceTimeout, match="during a motion"):
            robot.execute(cosine_move(q0, np.full(7, 0.1), 1.0))
        assert robot.state is State.ERROR
        emu.clear_faults("DeviceTimeout")
        robot.recover()
        robot.activate()
        q = robot.joint_state().positions_rad
        robot.execute(cosine_move(q, q0 - q, 1.0))
        np.testing.assert_allclose(robot.joint_state().positions_rad, q0, atol=1e-3)


def test_the_emulator_api_serves_the_record_and_refuses_the_rest(cell):
    emu = cell.emulator
    assert emu.time_s() == cell.clock().now_s()
    ply = emu.ply_state()
    rows, cols, _ = ply["positions"].shape
    assert ply["tacked"].shape == (rows, cols) and ply["tacked"].dtype == bool
    assert ply["positions_world"].shape == (rows, cols, 3)
    assert emu.roller_force_n("drape_robot") == emu.call("roller_force_n", "drape_robot")
    with pytest.raises(InvalidValue, match="refuses World.run"):
        emu.call("run", 1.0)
    with pytest.raises(InvalidValue, match="no public method '_update_ply'; methods: .*inject"):
        emu.call("_update_ply")
    with pytest.raises(InvalidValue, match="no fault kind 'Nope'; kinds: .*DeviceTimeout"):
        emu.clear_faults("Nope")
    with pytest.raises(InvalidValue, match="no arm 'nope'; arms: drape_robot"):
        emu.roller_force_n("nope")
    conn = cell.connection
    with pytest.raises(InvalidValue, match="no device 'nope'; devices: drape_robot"):
        conn.call("nope", "_joint_state")
    with pytest.raises(InvalidValue, match="no remote method 'close'; methods: .*_joint_state"):
        conn.call("drape_robot", "close")
    with pytest.raises(InvalidValue, match="no remote method '_capture'"):
        conn.call("drape_robot", "_capture")  # another kind's hook


class _TwoArgError(Exception):
    def __init__(self, a, b):  # pickles, but does not unpickle from its one message
        super().__init__(f"{a} and {b}")


def test_replies_that_do_not_pickle_come_back_as_hal_errors():
    reply = pickle.loads(emulated._encode(("err", _TwoArgError(1, 2), True), "x.y"))
    assert isinstance(reply[1], HalError) and "_TwoArgError: 1 and 2" in str(reply[1])
    assert reply[2] is True  # whether the device failed goes with it
    reply = pickle.loads(emulated._encode(("ok", lambda: None), "x.y"))
    assert reply[0] == "err" and "x.y" in str(reply[1])


def test_a_wrong_key_or_no_server_is_a_clear_error(cell, tmp_path):
    info = json.loads((cell.run_dir / "emulator.json").read_text())
    assert (cell.run_dir / "emulator.json").stat().st_mode & 0o777 == 0o600
    info["authkey"] = "00" * 32
    (tmp_path / "emulator.json").write_text(json.dumps(info))
    with pytest.raises(EmulatorError, match="refused the key"):
        connect(tmp_path)
    cell.ping()  # the server is unharmed
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(EmulatorNotRunning, match="no emulated cell was launched"):
        connect(empty)
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    info.update(pid=int(done.stdout), address=str(tmp_path / "gone.sock"))
    (empty / "emulator.json").write_text(json.dumps(info))
    with pytest.raises(EmulatorNotRunning, match=rf"is not running \(pid {int(done.stdout)}\)"):
        connect(empty)


def test_launch_refuses_a_second_cell_for_the_same_run(cell):
    with pytest.raises(EmulatorError, match=f"already runs .*pid {cell.pid}"):
        launch(EmulatorSpec(str(CONFIG)), cell.run_dir)


def test_world_for_config_takes_base_poses_and_start_joints(config):
    from drivers.pybullet.worlds import world_for_config

    T = np.eye(4)
    T[:3, 3] = (0.6, 0.6, 0.0)
    q = np.array([0.3, 0.5, -0.2, -1.4, 0.1, 0.9, 0.4])
    with pytest.raises(InvalidValue, match="'heater', not a robot of this cell; robots: drape"):
        world_for_config(config, poses={"heater": T})
    with pytest.raises(InvalidValue, match=r"q0\['drape_robot'\]: joint 2 at 3.0000 rad"):
        world_for_config(config, q0={"drape_robot": [0, 3.0, 0, 0, 0, 0, 0]})
    world = world_for_config(config, WorldOptions(ply=False), poses={"grasp_robot_right": T},
                             q0={"grasp_robot_right": q})  # fmt: skip
    with world:
        arm = world.arms["grasp_robot_right"]
        np.testing.assert_array_equal(arm.T_world_robot, T)
        np.testing.assert_allclose(arm.joint_state()[0], q, atol=1e-9)
        np.testing.assert_array_equal(world.arms["drape_robot"].T_world_robot,
                                      config.devices["drape_robot"].T_world_device)  # fmt: skip


# -- a process that dies, and one that resumes -----------------------------------------------

_CLIENT = r"""
import json, sys, time
import numpy as np
from pathlib import Path
from cell.emulated import EmulatorSpec, connect, launch
from cell.hal import JointTrajectory
from sim.world import WorldOptions

mode, run_dir, config = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
if mode == "launch":
    q0 = {"grasp_robot_right": [0.2, 0.35, 0.0, -1.7, 0.0, 1.1, 0.0]}
    spec = EmulatorSpec(config, WorldOptions(ply=False), q0=q0, linger_s=30.0)
    handle = launch(spec, run_dir)
else:
    handle = connect(run_dir)
robot = handle.devices()["grasp_robot_right"]
robot.configure()
robot.activate()
clock = handle.clock()
q0 = robot.joint_state().positions_rad
dq = np.array([0.5, -0.3, 0.4, 0.3, -0.4, 0.3, 0.5])
t = np.linspace(0.0, 3.0, 31)
s = (1 - np.cos(np.pi * t / 3.0)) / 2
sd = np.pi / 6.0 * np.sin(np.pi * t / 3.0)
robot.start(JointTrajectory(t, q0 + np.outer(s, dq), np.outer(sd, dq)))
t0 = clock.now_s()
while clock.now_s() - t0 < 1.5 - 1e-9:
    clock.sleep(0.1)
q = robot.joint_state().positions_rad
print(json.dumps({"q0": q0.tolist(), "dq": dq.tolist(), "q": q.tolist(), "t": clock.now_s(),
                  "pid": handle.pid}), flush=True)
time.sleep(120)  # half-way through the motion: wait to be killed
"""


def _killed_mid_motion(mode, run_dir):
    """Run a client that starts a 3 s motion; SIGKILL its process group half-way."""
    child = subprocess.Popen(
        [sys.executable, "-c", _CLIENT, mode, str(run_dir), str(CONFIG)],
        stdout=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True,
    )  # fmt: skip
    try:
        line = child.stdout.readline()
    finally:
        # The whole group, as a terminal's kill would: the emulated cell must not be in it.
        os.killpg(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
        child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    assert line, "the client died before reaching the middle of its motion"
    return json.loads(line)


@pytest.mark.slow
def test_a_client_killed_mid_motion_leaves_the_cell_running_and_the_next_resumes(tmp_path):
    seen = _killed_mid_motion("launch", tmp_path)
    np.testing.assert_allclose(seen["q0"][0], 0.2, atol=1e-3)  # the spec's start joints
    handle = connect(tmp_path)
    watcher = connect(tmp_path)  # a second client, to see the cell go at the end
    try:
        assert handle.pid == seen["pid"]
        # Nobody slept on the clock since the kill: the emulator stood still.
        assert handle.emulator.time_s() == seen["t"]
        robot = handle.devices()["grasp_robot_right"]
        robot.configure()
        robot.activate()  # adopted as it is: configured and moving
        assert robot.motion_status() is MotionStatus.RUNNING
        q0, dq = np.array(seen["q0"]), np.array(seen["dq"])
        q = robot.joint_state().positions_rad
        np.testing.assert_array_equal(q, seen["q"])
        progress = (q - q0) @ dq / (dq @ dq)
        assert 0.3 < progress < 0.7, progress  # part-way, neither at the start nor the end
        robot.stop()
        assert robot.wait() is MotionStatus.STOPPED
        q_stop = robot.joint_state().positions_rad
        assert progress <= (q_stop - q0) @ dq / (dq @ dq) < 0.9
        robot.execute(cosine_move(q_stop, -dq / 4, 1.0))
        np.testing.assert_allclose(robot.joint_state().positions_rad, q_stop - dq / 4,
                                   atol=1e-3)  # fmt: skip
        handle.close()

        # Killed again mid-motion: the next client's wait() gives it the time it has left.
        seen = _killed_mid_motion("connect", tmp_path)
        handle = connect(tmp_path)
        robot = handle.devices()["grasp_robot_right"]
        robot.configure()
        robot.activate()
        assert robot.wait() is MotionStatus.DONE
        np.testing.assert_allclose(robot.joint_state().positions_rad,
                                   np.array(seen["q0"]) + dq, atol=1e-3)  # fmt: skip
    finally:
        handle.shutdown()
    assert not emulated._alive(seen["pid"])
    watched = watcher.devices()["grasp_robot_right"]
    with pytest.raises(DeviceTimeout, match="robot 'grasp_robot_right' did not answer"):
        watched.configure()
    with pytest.raises(EmulatorNotRunning, match=rf"is not running \(pid {seen['pid']}\)"):
        connect(tmp_path)


@pytest.mark.slow
def test_an_orphaned_cell_ends_after_its_linger_time(tmp_path):
    # A run folder too deep for an AF_UNIX path (107 bytes) gets its socket in /tmp.
    run_dir = tmp_path / ("a-run-folder-with-a-long-name-" * 4)
    handle = launch(EmulatorSpec(str(CONFIG), WorldOptions(ply=False), linger_s=1.0), run_dir)
    address = Path(json.loads((run_dir / "emulator.json").read_text())["address"])
    assert address.exists() and run_dir not in address.parents
    pid = handle.pid
    try:
        time.sleep(1.5)  # a connected client keeps it, however long it is quiet
        robot = handle.devices()["drape_robot"]
        robot.configure()
        handle.close()
        t0 = time.monotonic()
        while emulated._alive(pid) and time.monotonic() - t0 < 20.0:
            time.sleep(0.05)
        gone_after_s = time.monotonic() - t0
        assert not emulated._alive(pid)
    finally:
        if emulated._alive(pid):
            handle.shutdown()
    assert 0.9 < gone_after_s < 10.0
    assert not address.parent.exists()  # socket and its folder removed
    assert "no client for" in (run_dir / "emulator.log").read_text()
    with pytest.raises(DeviceTimeout, match="robot 'drape_robot' did not answer"):
        robot.joint_state()
    assert robot.state is State.ERROR
