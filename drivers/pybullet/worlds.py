"""Which emulated world a PyBullet fake talks to: the one the cell passes, or a shared default.

Builds a world from a cell configuration (duck-typed, so this never imports ``cell.config``)
and keeps one default world per process for devices built without one (``layup cell check``).
"""

from __future__ import annotations

import atexit
import threading
from typing import Any

import numpy as np

from sim.camera import Pinhole
from sim.world import World, WorldOptions

_default: World | None = None
_default_lock = threading.Lock()


def default_world() -> World:
    """The process's shared default world (built on first use, closed at exit)."""
    global _default
    with _default_lock:
        if _default is None:
            _default = World(WorldOptions())
            atexit.register(_default.close)
        return _default


def pinhole(intrinsics: Any) -> Pinhole:
    """The emulator's intrinsics from the HAL's ``CameraIntrinsics``."""
    k = intrinsics
    return Pinhole(int(k.width), int(k.height), float(k.fx), float(k.fy), float(k.cx), float(k.cy))


def world_for_config(config: Any, options: WorldOptions | None = None) -> World:
    """An emulated world holding every device of a cell configuration.

    Draping robots carry the roller and grasping robots the gripper; each gripper's fingers
    are those of the robot it is ``mounted_on``. Pass the result to ``build_cell(config,
    world=world)`` so that every fake shares it.
    """
    world = World(options)
    try:
        for spec in config.devices.values():
            if spec.kind == "robot":
                lim = spec.limits
                world.add_arm(
                    spec.name,
                    np.asarray(spec.T_world_device),
                    "roller" if spec.role == "draping" else "gripper",
                    max_torque_nm=np.asarray(lim.max_torque_nm),
                    max_speed_rad_s=np.asarray(lim.max_speed_rad_s),
                )
            elif spec.kind == "gripper":
                world.add_gripper(spec.name, spec.mounted_on)
            elif spec.kind == "heater":
                world.add_heater(spec.name)
            elif spec.kind == "camera":
                world.add_camera(spec.name, np.asarray(spec.T_world_device),
                                 pinhole(spec.intrinsics))  # fmt: skip
    except BaseException:
        world.close()
        raise
    return world
