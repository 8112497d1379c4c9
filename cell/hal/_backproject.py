"""Compiled back-projection of a depth image: :func:`cell.hal.camera.backproject`'s kernel.

One pass counts the valid pixels, a second writes their points, so a frame costs two reads
of the image and one write of the points, whatever the pattern of invalid pixels. The numpy
version (:func:`cell.hal.camera.backproject_numpy`) is the reference the tests compare it to.
Imported with the first frame, not with the HAL, so that importing the HAL does not load
numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def valid_points(depth: np.ndarray, rx: np.ndarray, ry: np.ndarray) -> np.ndarray:
    """``(rx z, ry z, z)`` of the pixels with a finite ``z > 0``, row-major, float64 (N, 3).

    ``depth``, ``rx`` and ``ry`` are (H, W) (the caller checks the shapes).
    """
    h, w = depth.shape
    n = 0
    for i in range(h):
        for j in range(w):
            z = depth[i, j]
            if z > 0 and z < np.inf:  # False for NaN
                n += 1
    out = np.empty((n, 3))
    k = 0
    for i in range(h):
        for j in range(w):
            z = depth[i, j]
            if z > 0 and z < np.inf:
                zf = np.float64(z)
                out[k, 0] = rx[i, j] * zf
                out[k, 1] = ry[i, j] * zf
                out[k, 2] = zf
                k += 1
    return out
