"""Run every HAL contract against the in-memory reference devices."""

from __future__ import annotations

import numpy as np
import pytest
from camera_contract import CameraContract
from gripper_contract import GripperContract
from heater_contract import HeaterContract
from memory_devices import MemoryCamera, MemoryGripper, MemoryHeater, MemoryRobot
from robot_contract import RobotContract, cosine_move

from cell.hal import LimitViolation


class TestMemoryRobot(RobotContract):
    @pytest.fixture
    def make_robot(self):
        return lambda limits=None: MemoryRobot("arm", limits=limits)

    def let_time_pass(self, robot, seconds):
        robot.advance(seconds)

    @pytest.fixture
    def controller_impedance(self):
        def read(robot):
            c = robot.impedance_hook
            return None if c is None else (c.stiffness_n_m, c.contact_force_n)

        return read

    def test_refused_commands_never_reach_the_driver(self, active):
        q0 = active.joint_state().positions_rad
        with pytest.raises(LimitViolation):
            active.execute(cosine_move(q0, np.r_[0, 0, 0, 0, 0, 0.3, 0], 0.1))
        assert active.calls == []


class TestMemoryCamera(CameraContract):
    @pytest.fixture
    def make_camera(self):
        return lambda: MemoryCamera("cam")


class TestMemoryGripper(GripperContract):
    @pytest.fixture
    def make_gripper(self):
        return lambda: MemoryGripper("gripper")

    @pytest.fixture
    def place_object(self):
        def place(gripper, present):
            gripper.object_present = present

        return place

    @pytest.fixture
    def pulses_made(self):
        return lambda gripper: len(gripper.pulses)


class TestMemoryHeater(HeaterContract):
    @pytest.fixture
    def make_heater(self):
        return lambda: MemoryHeater("heater")
