"""Depth rendering of the cell with TinyRenderer (DIRECT mode), static bodies cached per pose.

Moving bodies render per frame in a mirror client, composited by nearer depth; no noise, no HAL.
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from sim.camera import Pinhole, buffer_to_depth, projection_matrix, view_matrix
from sim.urdf import ToolSpec, arm_urdf


class _Client:
    def __init__(self) -> None:
        self.id = pb.connect(pb.DIRECT)

    def close(self) -> None:
        if self.id >= 0:
            try:
                pb.disconnect(physicsClientId=self.id)
            except pb.error:  # already gone (interpreter shutdown)
                pass
            self.id = -1


class SceneRenderer:
    """Renders metric depth of the cell for any number of cameras.

    Args:
        near_m: Near clipping plane, m.
        far_m: Far clipping plane, m (beyond it nothing is seen).
        arm_triangles: Triangles per arm link in the rendered arms (None: the full meshes).
            The iiwa's visual meshes have 1-3 thousand per link, detail far below what a
            depth camera at a metre resolves; rasterising them dominated a frame.
    """

    def __init__(
        self, near_m: float = 0.1, far_m: float = 4.0, arm_triangles: int | None = 600
    ) -> None:
        self.near_m, self.far_m = float(near_m), float(far_m)
        self.arm_triangles = arm_triangles
        self._static = _Client()
        self._dynamic = _Client()
        self._static_version = 0
        self._cache: dict[tuple, np.ndarray] = {}
        self._arms: dict[str, tuple[int, list[int]]] = {}
        self._ply_body: int | None = None
        self._ply_vertices: np.ndarray | None = None
        self._static_bodies: dict[str, int] = {}

    def close(self) -> None:
        """Disconnect both render clients (idempotent)."""
        self._static.close()
        self._dynamic.close()

    # -- scene content ---------------------------------------------------------------------

    def add_static_box(self, name: str, half_extents: np.ndarray, T_world: np.ndarray) -> None:
        """A static box (the table) seen by the cameras."""
        c = self._static.id
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=c)
        self._static_bodies[name] = pb.createMultiBody(
            0, -1, vis, T_world[:3, 3].tolist(), _quat(T_world[:3, :3]), physicsClientId=c
        )
        self._invalidate()

    def add_static_mesh(
        self, name: str, vertices: np.ndarray, faces: np.ndarray, T_world: np.ndarray
    ) -> None:
        """A static triangle mesh (the mold) at ``T_world``."""
        c = self._static.id
        vis = pb.createVisualShape(
            pb.GEOM_MESH,
            vertices=np.asarray(vertices, float).tolist(),
            indices=np.asarray(faces, int).reshape(-1).tolist(),
            physicsClientId=c,
        )
        self._static_bodies[name] = pb.createMultiBody(
            0, -1, vis, T_world[:3, 3].tolist(), _quat(T_world[:3, :3]), physicsClientId=c
        )
        self._invalidate()

    def move_static(self, name: str, T_world: np.ndarray) -> None:
        """Move a static body (a misplaced mold); the cached backgrounds are redrawn."""
        pb.resetBasePositionAndOrientation(
            self._static_bodies[name], T_world[:3, 3].tolist(), _quat(T_world[:3, :3]),
            physicsClientId=self._static.id,
        )  # fmt: skip
        self._invalidate()

    def add_arm(self, name: str, tool: ToolSpec, T_world_robot: np.ndarray) -> None:
        """A visual mirror of an arm (its joints are copied before every frame)."""
        c = self._dynamic.id
        body = pb.loadURDF(
            arm_urdf(tool, self.arm_triangles),
            T_world_robot[:3, 3].tolist(),
            _quat(T_world_robot[:3, :3]),
            useFixedBase=True,
            physicsClientId=c,
        )
        self._arms[name] = (body, list(range(7)))

    def _invalidate(self) -> None:
        self._static_version += 1
        self._cache.clear()

    # -- per frame -------------------------------------------------------------------------

    def sync_arm(self, name: str, q_rad: np.ndarray) -> None:
        """Copy an arm's joint positions into the mirror."""
        body, joints = self._arms[name]
        for j in joints:
            pb.resetJointState(body, j, float(q_rad[j]), physicsClientId=self._dynamic.id)

    def sync_ply(self, vertices_world: np.ndarray | None, faces: np.ndarray | None) -> None:
        """Replace the ply's render mesh (or remove it with ``None``).

        PyBullet cannot move a visual mesh's vertices nor free a visual shape, so a changed ply
        is a new shape: only rebuilt when the ply moved since the last frame.
        """
        c = self._dynamic.id
        last = self._ply_vertices
        if vertices_world is not None and last is not None and np.array_equal(last, vertices_world):
            return
        self._ply_vertices = None if vertices_world is None else np.array(vertices_world)
        if self._ply_body is not None:
            pb.removeBody(self._ply_body, physicsClientId=c)
            self._ply_body = None
        if vertices_world is None or faces is None:
            return
        vis = pb.createVisualShape(
            pb.GEOM_MESH,
            vertices=np.asarray(vertices_world, float).tolist(),
            indices=np.asarray(faces, int).reshape(-1).tolist(),
            rgbaColor=[0.1, 0.1, 0.1, 1.0],
            physicsClientId=c,
        )
        self._ply_body = pb.createMultiBody(0, -1, vis, [0, 0, 0], physicsClientId=c)

    def _raw(self, client: int, k: Pinhole, T_world_camera: np.ndarray) -> np.ndarray:
        out = pb.getCameraImage(
            k.width,
            k.height,
            viewMatrix=view_matrix(T_world_camera),
            projectionMatrix=projection_matrix(k, self.near_m, self.far_m),
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_NO_SEGMENTATION_MASK,
            shadow=0,
            physicsClientId=client,
        )
        buf = np.asarray(out[3], dtype=np.float32).reshape(k.height, k.width)
        return buffer_to_depth(buf, self.near_m, self.far_m)

    def background(self, k: Pinhole, T_world_camera: np.ndarray) -> np.ndarray:
        """Depth of the static bodies alone (cached per camera and static pose), m."""
        key = (k, np.asarray(T_world_camera, float).tobytes(), self._static_version)
        bg = self._cache.get(key)
        if bg is None:
            bg = self._raw(self._static.id, k, T_world_camera)
            bg.setflags(write=False)
            self._cache[key] = bg
        return bg

    def depth(self, k: Pinhole, T_world_camera: np.ndarray) -> np.ndarray:
        """True metric depth of the whole scene, m, (H, W); ``inf`` where nothing is seen."""
        bg = self.background(k, T_world_camera)
        fg = self._raw(self._dynamic.id, k, T_world_camera)
        return np.minimum(bg, fg)


def _quat(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, float)).as_quat().tolist()
