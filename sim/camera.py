"""The emulated depth camera's optics and sensor: projection, depth in metres, noise, dropouts.

Noise and dropouts are seeded per frame. It neither renders (``sim.render``) nor knows the HAL.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The OpenCV optical frame (x right, y down, z forward) seen from OpenGL's camera frame
#: (x right, y up, z backward): a half-turn about x.
T_CV_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Pinhole:
    """Intrinsics of a depth image in pixels (OpenCV convention, pixel centres at integers)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class DepthNoise:
    """The depth sensor's error model.

    Attributes:
        sigma_rel: Standard deviation of the depth error as a fraction of the depth (a D415
            is about 0.2-2 % of the range; 0 disables noise).
        dropout: Probability that a pixel has no measurement (0 disables dropouts).
        min_range_m: Nearest measurable depth, m (closer pixels read as missing).
        max_range_m: Farthest measurable depth, m (farther pixels read as missing).
    """

    sigma_rel: float = 0.002
    dropout: float = 0.01
    min_range_m: float = 0.3
    max_range_m: float = 3.0

    def __post_init__(self) -> None:
        if not (self.sigma_rel >= 0 and 0 <= self.dropout < 1):
            raise ValueError("need sigma_rel >= 0 and 0 <= dropout < 1")
        if not 0 < self.min_range_m < self.max_range_m:
            raise ValueError("need 0 < min_range_m < max_range_m")


def view_matrix(T_world_camera: np.ndarray) -> list[float]:
    """PyBullet (column-major OpenGL) view matrix of an OpenCV optical frame pose."""
    T_world_gl = np.asarray(T_world_camera, dtype=float) @ T_CV_GL
    return np.linalg.inv(T_world_gl).T.reshape(-1).tolist()


def projection_matrix(k: Pinhole, near_m: float, far_m: float) -> list[float]:
    """PyBullet (column-major) projection whose pixel (u, v) centres match the pinhole model.

    From ``u = fx x / z + cx`` and image row 0 at the top, so an off-centre principal point is
    honoured too. PyBullet's renderer samples pixel u at NDC ``2 u / W - 1`` and row v at
    ``1 - 2 (v + 1) / H`` (measured: a symmetric mold's image centres on it, tested).
    """
    W, H = k.width, k.height
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * k.fx / W
    P[0, 2] = 1.0 - 2.0 * k.cx / W
    P[1, 1] = 2.0 * k.fy / H
    P[1, 2] = 2.0 * (k.cy + 1.0) / H - 1.0
    P[2, 2] = -(far_m + near_m) / (far_m - near_m)
    P[2, 3] = -2.0 * far_m * near_m / (far_m - near_m)
    P[3, 2] = -1.0
    return P.T.reshape(-1).tolist()


def buffer_to_depth(buffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Metric depth along the optical axis from an OpenGL depth buffer in [0, 1], m.

    Pixels at the far plane (nothing rendered) become ``inf``.
    """
    d = np.asarray(buffer, dtype=np.float64)
    z = far_m * near_m / (far_m - (far_m - near_m) * d)
    z[d >= 1.0 - 1e-7] = np.inf
    return z


def apply_noise(
    depth_m: np.ndarray, noise: DepthNoise, rng: np.random.Generator
) -> np.ndarray:
    """The measured depth image (float32, 0 = no measurement) from the true depth, m."""
    z = np.asarray(depth_m, dtype=np.float32)
    valid = np.isfinite(z) & (z >= noise.min_range_m) & (z <= noise.max_range_m)
    z = np.where(valid, z, np.float32(0.0))
    if noise.sigma_rel > 0:
        # float32 draws: the sensor's own resolution is far coarser than their rounding.
        z = z * (1.0 + np.float32(noise.sigma_rel) * rng.standard_normal(z.shape, np.float32))
    if noise.dropout > 0:
        valid &= rng.random(z.shape, np.float32) >= noise.dropout
    return np.where(valid, z, np.float32(0.0)).astype(np.float32)
