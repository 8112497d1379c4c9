"""Synthetic depth scenes for the registration tests: a mold on a table seen from above.

Ray-cast with Open3D (exact pinhole, pixel centres at integers), noise from the emulator's
sensor model, so that unit tests need no PyBullet world.
"""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d

from cell.hal.camera import CameraIntrinsics, DepthFrame, backproject
from sim.camera import DepthNoise, apply_noise

K = CameraIntrinsics.from_fov(640, 480, 65.0)
#: The emulator's default sensor: 0.2 % of range, 1 % dropouts.
NOISE = DepthNoise()


def down_camera(height_m: float = 1.4) -> np.ndarray:
    """The cell's camera: optical axis straight down from ``height_m`` above the origin."""
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = height_m
    return T


def yaw_pose(x: float, y: float, yaw_deg: float, z: float = 0.0) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


def render_depth(
    meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    T_world_camera: np.ndarray,
    k: CameraIntrinsics = K,
    table: bool = True,
) -> np.ndarray:
    """True depth (H, W) float32 of meshes ``(vertices, faces, T_world_mesh)``, inf on misses."""
    scene = o3d.t.geometry.RaycastingScene()
    for verts, faces, T in meshes:
        v = verts @ T[:3, :3].T + T[:3, 3]
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                            o3d.core.Tensor(faces.astype(np.uint32)))  # fmt: skip
    if table:
        v = np.array([[-1.5, -1.0, 0.0], [1.5, -1.0, 0.0], [1.5, 1.0, 0.0], [-1.5, 1.0, 0.0]])
        f = np.array([[0, 1, 2], [0, 2, 3]])
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                            o3d.core.Tensor(f.astype(np.uint32)))  # fmt: skip
    u, w = np.meshgrid(np.arange(k.width), np.arange(k.height))
    d_cam = np.stack([(u - k.cx) / k.fx, (w - k.cy) / k.fy, np.ones_like(u, float)], -1)
    d_world = d_cam @ np.asarray(T_world_camera)[:3, :3].T
    o = np.broadcast_to(np.asarray(T_world_camera)[:3, 3], d_world.shape)
    rays = np.concatenate([o, d_world], -1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return t.astype(np.float32)  # the ray direction has unit z in the camera: t is depth


def frames(
    meshes, T_world_camera: np.ndarray, n: int = 3, seed: int = 0,
    noise: DepthNoise = NOISE, k: CameraIntrinsics = K,
) -> list[DepthFrame]:
    """``n`` noisy frames of one still scene (seeded per frame)."""
    truth = render_depth(meshes, T_world_camera, k)
    out = []
    for i in range(n):
        depth = apply_noise(truth, noise, np.random.default_rng([seed, i]))
        out.append(DepthFrame(depth, k, T_world_camera, backproject(depth, k)))
    return out


def mold_meshes(mold, T_world_mold: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    verts, faces = mold.mesh_arrays()
    return [(verts, faces, T_world_mold)]
