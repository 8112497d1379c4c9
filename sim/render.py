"""Depth rendering of the cell with TinyRenderer (DIRECT mode), static bodies cached per pose.

Moving bodies render in mirror clients, cached while still and cropped to where they are in
the image, composited by nearer depth; no noise, no HAL.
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


class _Layer:
    """One moving body (an arm, the ply) alone in its own render client.

    Its depth is cached per camera while the body does not move, and rendered only inside
    the rectangle of the image its bounding box projects to.
    """

    def __init__(self) -> None:
        self.client = _Client()
        self.body: int | None = None
        #: Points bounding the body when it has no collision shapes to take a box from.
        self.points: np.ndarray | None = None
        self.version = 0
        # camera key -> (version, (u0, v0, u1, v1) or None when out of view, depth)
        self.cache: dict[tuple, tuple[int, tuple[int, int, int, int] | None, np.ndarray]] = {}

    def moved(self) -> None:
        self.version += 1

    def bounds(self) -> np.ndarray | None:
        """Corners of the body's bounding box in the world, (8, 3), or None if it is empty."""
        if self.body is None:
            return None
        if self.points is not None:
            lo_ = self.points.min(axis=0) - _BOUNDS_MARGIN_M
            hi_ = self.points.max(axis=0) + _BOUNDS_MARGIN_M
            return np.array([[x, y, z] for x in (lo_[0], hi_[0]) for y in (lo_[1], hi_[1])
                             for z in (lo_[2], hi_[2])])  # fmt: skip
        c = self.client.id
        lo, hi = [], []
        for link in range(-1, pb.getNumJoints(self.body, physicsClientId=c)):
            a, b = pb.getAABB(self.body, link, physicsClientId=c)
            lo.append(a)
            hi.append(b)
        lo_, hi_ = np.min(lo, axis=0) - _BOUNDS_MARGIN_M, np.max(hi, axis=0) + _BOUNDS_MARGIN_M
        return np.array([[x, y, z] for x in (lo_[0], hi_[0]) for y in (lo_[1], hi_[1])
                         for z in (lo_[2], hi_[2])])  # fmt: skip

    def close(self) -> None:
        self.client.close()


#: Margin around a moving body's bounding box when choosing the pixels to render, m (visual
#: meshes may stick out of the collision shapes the box is taken from).
_BOUNDS_MARGIN_M = 0.03


class SceneRenderer:
    """Renders metric depth of the cell for any number of cameras.

    Static bodies (table, mold) render once per camera and pose. Each moving body (an arm,
    the ply) lives alone in its own render client: its depth is kept per camera until it
    moves, and when it has moved it is rendered only inside the rectangle its bounding box
    covers in the image (TinyRenderer's cost grows with the pixels it fills and clears, and
    an arm covers a small part of the view). The frame is the nearest depth of all layers.
    ``layers=False`` renders every moving body in one client over the whole image per frame
    (the earlier way, kept to compare against).

    Args:
        near_m: Near clipping plane, m.
        far_m: Far clipping plane, m (beyond it nothing is seen).
        arm_triangles: Triangles per arm link in the rendered arms (None: the full meshes).
            The iiwa's visual meshes have 1-3 thousand per link, detail far below what a
            depth camera at a metre resolves; rasterising them dominated a frame.
        layers: Per-body layers, cached and cropped (see above).
    """

    def __init__(
        self,
        near_m: float = 0.1,
        far_m: float = 4.0,
        arm_triangles: int | None = 600,
        layers: bool = True,
    ) -> None:
        self.near_m, self.far_m = float(near_m), float(far_m)
        self.arm_triangles = arm_triangles
        self.layers = bool(layers)
        self._static = _Client()
        self._static_version = 0
        self._cache: dict[tuple, np.ndarray] = {}
        self._static_bodies: dict[str, int] = {}
        # Without layers every moving body shares one client (the "dynamic" layer).
        self._shared = None if self.layers else _Layer()
        self._arms: dict[str, tuple[_Layer, int, list[int]]] = {}
        self._ply = self._shared or _Layer()
        self._ply_vertices: np.ndarray | None = None

    def close(self) -> None:
        """Disconnect every render client (idempotent)."""
        self._static.close()
        for layer in self._all_layers():
            layer.close()

    def _all_layers(self) -> list[_Layer]:
        if self._shared is not None:
            return [self._shared]
        return [layer for layer, _, _ in self._arms.values()] + [self._ply]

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
        layer = self._shared or _Layer()
        body = pb.loadURDF(
            arm_urdf(tool, self.arm_triangles),
            T_world_robot[:3, 3].tolist(),
            _quat(T_world_robot[:3, :3]),
            useFixedBase=True,
            physicsClientId=layer.client.id,
        )
        layer.body = body
        layer.moved()
        self._arms[name] = (layer, body, list(range(7)))

    def _invalidate(self) -> None:
        self._static_version += 1
        self._cache.clear()

    # -- per frame -------------------------------------------------------------------------

    def sync_arm(self, name: str, q_rad: np.ndarray) -> None:
        """Copy an arm's joint positions into the mirror (a layer that did not move is kept)."""
        layer, body, joints = self._arms[name]
        c = layer.client.id
        q = np.asarray(q_rad, dtype=float)
        now = [s[0] for s in pb.getJointStates(body, joints, physicsClientId=c)]
        if np.array_equal(now, q[: len(joints)]):
            return
        for j in joints:
            pb.resetJointState(body, j, float(q[j]), physicsClientId=c)
        layer.moved()

    def sync_ply(self, vertices_world: np.ndarray | None, faces: np.ndarray | None) -> None:
        """Replace the ply's render mesh (or remove it with ``None``).

        PyBullet cannot move a visual mesh's vertices nor free a visual shape, so a changed ply
        is a new shape: only rebuilt when the ply moved since the last frame.
        """
        layer = self._ply
        c = layer.client.id
        last = self._ply_vertices
        if vertices_world is not None and last is not None and np.array_equal(last, vertices_world):
            return
        self._ply_vertices = None if vertices_world is None else np.array(vertices_world)
        layer.moved()
        if self._ply_body is not None:
            pb.removeBody(self._ply_body, physicsClientId=c)
            self._ply_body = None
            if self._shared is None:
                layer.body = layer.points = None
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
        if self._shared is None:
            layer.body = self._ply_body
            layer.points = self._ply_vertices

    _ply_body: int | None = None

    def _raw(self, client: int, k: Pinhole, T_world_camera: np.ndarray) -> np.ndarray:
        """Depth of what ``client`` holds, m (the light changes colours only)."""
        return self._raw_rgb(client, k, T_world_camera)[1]

    def background(self, k: Pinhole, T_world_camera: np.ndarray) -> np.ndarray:
        """Depth of the static bodies alone (cached per camera and static pose), m."""
        key = (k, np.asarray(T_world_camera, float).tobytes(), self._static_version)
        bg = self._cache.get(key)
        if bg is None:
            bg = self._raw(self._static.id, k, T_world_camera)
            bg.setflags(write=False)
            self._cache[key] = bg
        return bg

    def _rect(self, layer: _Layer, k: Pinhole, T_world_camera: np.ndarray):
        """Pixels ``(u0, v0, u1, v1)`` (end exclusive) the layer can cover, None if none.

        The whole image when part of its box is behind the camera (its projection unbounded).
        """
        corners = layer.bounds()
        if corners is None:
            return None
        T = np.asarray(T_world_camera, float)
        p = (corners - T[:3, 3]) @ T[:3, :3]  # camera frame
        if np.any(p[:, 2] <= self.near_m):
            return (0, 0, k.width, k.height)
        u = k.fx * p[:, 0] / p[:, 2] + k.cx
        v = k.fy * p[:, 1] / p[:, 2] + k.cy
        u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, k.width)
        v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, k.height)
        if u0 >= u1 or v0 >= v1:
            return None
        return (u0, v0, u1, v1)

    def _layer_depth(self, layer: _Layer, k: Pinhole, T_world_camera: np.ndarray):
        key = (k, np.asarray(T_world_camera, float).tobytes())
        hit = layer.cache.get(key)
        if hit is not None and hit[0] == layer.version:
            return hit[1], hit[2]
        rect = self._rect(layer, k, T_world_camera)
        depth = None
        if rect is not None:
            u0, v0, u1, v1 = rect
            # The same pinhole over a window of the image: the principal point moves by the
            # window's corner, so its pixels are the full image's pixels.
            sub = Pinhole(u1 - u0, v1 - v0, k.fx, k.fy, k.cx - u0, k.cy - v0)
            depth = self._raw(layer.client.id, sub, T_world_camera)
        layer.cache[key] = (layer.version, rect, depth)
        return rect, depth

    def depth(self, k: Pinhole, T_world_camera: np.ndarray) -> np.ndarray:
        """True metric depth of the whole scene, m, (H, W); ``inf`` where nothing is seen."""
        bg = self.background(k, T_world_camera)
        if self._shared is not None:
            fg = self._raw(self._shared.client.id, k, T_world_camera)
            return np.minimum(bg, fg)
        out = bg.copy()
        for layer in self._all_layers():
            rect, d = self._layer_depth(layer, k, T_world_camera)
            if rect is not None:
                u0, v0, u1, v1 = rect
                np.minimum(out[v0:v1, u0:u1], d, out=out[v0:v1, u0:u1])
        return out


    # -- pictures for people (the run's video), not for the depth camera ---------------------

    def _raw_rgb(self, client: int, k: Pinhole, T_world_camera: np.ndarray):
        out = pb.getCameraImage(
            k.width,
            k.height,
            viewMatrix=view_matrix(T_world_camera),
            projectionMatrix=projection_matrix(k, self.near_m, self.far_m),
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_NO_SEGMENTATION_MASK,
            shadow=0,
            lightDirection=[0.4, -0.6, 1.0],
            physicsClientId=client,
        )
        rgb = np.asarray(out[2], dtype=np.uint8).reshape(k.height, k.width, 4)[..., :3]
        buf = np.asarray(out[3], dtype=np.float32).reshape(k.height, k.width)
        return rgb, buffer_to_depth(buf, self.near_m, self.far_m)

    def picture(self, k: Pinhole, T_world_camera: np.ndarray) -> np.ndarray:
        """A lit colour picture of the whole scene, uint8 (H, W, 3).

        Each layer is rendered inside the rectangle it can cover and composited by nearer
        depth, as :meth:`depth` does; the static background is kept per camera and pose.
        """
        key = ("rgb", k, np.asarray(T_world_camera, float).tobytes(), self._static_version)
        bg = self._cache.get(key)
        if bg is None:
            bg = self._raw_rgb(self._static.id, k, T_world_camera)
            self._cache[key] = bg
        rgb, depth = bg[0].copy(), bg[1].copy()
        layers = [self._shared] if self._shared is not None else self._all_layers()
        for layer in layers:
            rect = (0, 0, k.width, k.height) if self._shared is not None else self._rect(
                layer, k, T_world_camera)
            if rect is None:
                continue
            u0, v0, u1, v1 = rect
            sub = Pinhole(u1 - u0, v1 - v0, k.fx, k.fy, k.cx - u0, k.cy - v0)
            c, d = self._raw_rgb(layer.client.id, sub, T_world_camera)
            near = d < depth[v0:v1, u0:u1]
            rgb[v0:v1, u0:u1][near] = c[near]
            depth[v0:v1, u0:u1][near] = d[near]
        return rgb


def _quat(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, float)).as_quat().tolist()
