"""``pybullet.camera``: an emulated depth camera rendering the emulated cell.

Implements only the DepthCamera hook on ``sim.World``; back-projection stays in ``cell.hal``.
"""

from __future__ import annotations

import numpy as np

from cell.hal.camera import CameraIntrinsics, DepthCamera
from cell.hal.errors import DeviceFault
from drivers.pybullet.base import SimDevice
from drivers.pybullet.worlds import pinhole
from sim.world import CameraFailure, World


class PyBulletCamera(SimDevice, DepthCamera):
    """A depth camera in the emulated cell.

    Args:
        name: Device name (the camera's name in the world).
        intrinsics: Image intrinsics.
        T_world_camera: Optical-frame pose in the world, 4x4.
        world: The shared emulated world (the process default if None).
    """

    def __init__(
        self,
        name: str,
        *,
        intrinsics: CameraIntrinsics,
        T_world_camera: np.ndarray,
        world: World | None = None,
    ) -> None:
        super().__init__(name, intrinsics=intrinsics, T_world_camera=T_world_camera)
        self._world_arg = world
        self.world = None

    def _on_configure(self) -> None:
        world = self._attach()
        with world.lock:
            if self.name not in world.cameras:
                world.add_camera(self.name, np.array(self.T_world_camera), pinhole(self.intrinsics))

    def _on_shutdown(self) -> None:
        pass

    def _capture(self) -> tuple[np.ndarray, float]:
        world = self._answer()
        try:
            return world.capture(self.name)
        except CameraFailure as exc:
            raise DeviceFault(str(exc)) from exc
