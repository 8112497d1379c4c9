"""The HAL contracts run against the PyBullet fakes on a shared emulated world."""

from __future__ import annotations

import numpy as np
import pytest
from camera_contract import CameraContract
from conftest import yaw_pose
from gripper_contract import GripperContract
from heater_contract import HeaterContract
from robot_contract import RobotContract

from cell.hal import CameraIntrinsics, iiwa14_datasheet_limits
from drivers.pybullet.camera import PyBulletCamera
from drivers.pybullet.gripper import PyBulletGripper
from drivers.pybullet.heater import PyBulletHeater
from drivers.pybullet.robot import PyBulletRobot
from sim.world import World, WorldOptions


class TestPyBulletRobot(RobotContract):
    # A PD-tracked emulated arm ends within its in-position window, not at the exact sample.
    position_tolerance_rad = 1e-3

    @pytest.fixture
    def make_robot(self, world):
        self.world = world

        def make(limits=None):
            return PyBulletRobot(
                "arm", limits=limits or iiwa14_datasheet_limits(),
                T_world_robot=yaw_pose(0.0, -0.75, 90), world=world, tool="roller",
            )  # fmt: skip

        return make

    def let_time_pass(self, robot, seconds):
        self.world.run(seconds)

    @pytest.fixture
    def controller_impedance(self, world):
        return lambda robot: world.arm_impedance(robot.arm.name)


class TestPyBulletGripper(GripperContract):
    @pytest.fixture
    def make_gripper(self, world):
        return lambda: PyBulletGripper("gripper", world=world, mounted_on="grasp")

    @pytest.fixture
    def place_object(self, world):
        def place(gripper, present):
            ply = world.ply
            ply.release(gripper.name)
            ply.positions = np.array(ply.last_result.positions)
            if present:
                # Put a free grasp point of the ply between the fingers.
                T_mold_tcp = np.linalg.inv(world.T_world_mold) @ world.arms["grasp"].T_world_tcp()
                nodes = ply.grasp_pairs[0]
                ply.positions[nodes[:, 0], nodes[:, 1]] = T_mold_tcp[:3, 3]

        return place

    @pytest.fixture
    def pulses_made(self, world):
        return lambda gripper: world.grippers[gripper.name].air_pulses


class TestPyBulletHeater(HeaterContract):
    settle_time_s = 2.0

    @pytest.fixture(scope="class")
    @classmethod
    def heater_world(cls):
        w = World(WorldOptions(ply=False))
        w.start_clock(realtime_factor=20.0)
        yield w
        w.close()

    @pytest.fixture
    def make_heater(self, heater_world):
        names = iter(range(1000))
        return lambda: PyBulletHeater(f"heater{next(names)}", world=heater_world)


class TestPyBulletCamera(CameraContract):
    @pytest.fixture
    def make_camera(self, world):
        T = np.diag([1.0, -1.0, -1.0, 1.0])
        T[2, 3] = 1.4
        k = CameraIntrinsics.from_fov(640, 480, 65.0)
        return lambda: PyBulletCamera("camera", intrinsics=k, T_world_camera=T, world=world)


def test_cell_config_tells_the_emulated_gripper_which_robot_carries_it(world):
    # The configuration's key is `mounted_on`; the driver takes the same name, so the cell
    # hands it over (a differently named parameter would silently never receive it).
    from pathlib import Path

    from cell.config import build_device, load_config

    cfg = load_config(Path(__file__).resolve().parents[3] / "configs" / "sim.yaml")
    gripper = build_device(cfg.devices["gripper_left"], world=world)
    assert isinstance(gripper, PyBulletGripper)
    assert gripper.mounted_on == "grasp_robot_left"
