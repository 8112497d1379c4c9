import numpy as np


class HalfSpace:
    """Solid below the plane n . p = offset (n unit): distance 0 inside, exact gradient."""

    def __init__(self, normal, offset):
        self.n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
        self.offset = float(offset)

    def distance(self, p_mold):
        return np.maximum(p_mold @ self.n - self.offset, 0.0)

    def gradient(self, p_mold):
        out = np.tile(self.n, (len(p_mold), 1))
        out[p_mold @ self.n - self.offset <= 0.0] = 0.0
        return out


class Ball:
    """A solid ball; only ``distance``, so callers fall back to differencing the field."""

    def __init__(self, center, radius):
        self.c = np.asarray(center, dtype=float)
        self.r = float(radius)

    def distance(self, p_mold):
        return np.maximum(np.linalg.norm(p_mold - self.c, axis=1) - self.r, 0.0)
