"""The built-in parametric molds A-F of the paper (Table 1, Sec. 7.9) and two reference shapes.

Each is an analytic, C1-smooth height field on a base plate whose flat rim is the bagging
flange; F has a vertical face, so its skin is a graph in a frame tilted 45 degrees. Only
geometry lives here, plus the paper's mesh link length and stage count per mold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plans.surface import AnalyticHeightField, ProfileHeightField, Rect, Surface


@dataclass(frozen=True)
class BuiltinSpec:
    """Dimensions and the default job of a built-in mold (lengths in m).

    Attributes:
        name: Mold name (``A`` ... ``F``, ``cylinder``, ``sphere``).
        description: One line for ``layup molds``.
        size: Footprint length (x), width (y) and total height (z).
        flange: Width of the flat bagging margin round the perimeter.
        link: Mesh link length of the default ply (the paper's Table 1).
        ply_links: Default ply size in links, across x (width) and along y (length).
        stages: Number of drape stages excluding stage 0 (the paper's Table 1).
    """

    name: str
    description: str
    size: tuple[float, float, float]
    flange: float
    link: float
    ply_links: tuple[int, int]
    stages: int


def _bump(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raised cosine: 1 at t = 0, 0 for |t| >= 1, zero slope at both ends."""
    inside = np.abs(t) < 1.0
    g = np.where(inside, 0.5 * (1.0 + np.cos(np.pi * t)), 0.0)
    dg = np.where(inside, -0.5 * np.pi * np.sin(np.pi * t), 0.0)
    return g, dg


def _smoothstep(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quintic smoothstep: 0 for t <= 0, 1 for t >= 1, C2 at both ends."""
    tc = np.clip(t, 0.0, 1.0)
    s = tc**3 * (10.0 - 15.0 * tc + 6.0 * tc**2)
    ds = np.where((t > 0.0) & (t < 1.0), 30.0 * tc**2 * (1.0 - tc) ** 2, 0.0)
    return s, ds


def _plateau(x: np.ndarray, a: float, w: float) -> tuple[np.ndarray, np.ndarray]:
    """1 for |x| <= a, falling smoothly to 0 at |x| = a + w; returns value and d/dx."""
    s, ds = _smoothstep((a + w - np.abs(x)) / w)
    return s, -ds * np.sign(x) / w


SPECS: dict[str, BuiltinSpec] = {
    s.name: s
    for s in (
        BuiltinSpec(
            "A",
            "single curvature: tall cylindrical hump (ridge along y)",
            (0.500, 0.450, 0.200),
            0.030,
            0.032,
            (12, 12),
            4,
        ),
        BuiltinSpec(
            "B",
            "single curvature: hat section with tight concave fillets",
            (0.440, 0.220, 0.140),
            0.020,
            0.020,
            (20, 8),
            8,
        ),
        BuiltinSpec(
            "C",
            "double curvature: round dome with a concave rim",
            (0.570, 0.570, 0.110),
            0.035,
            0.025,
            (18, 18),
            16,
        ),
        BuiltinSpec(
            "D",
            "double curvature: pillow with saddle-shaped corners",
            (0.300, 0.300, 0.056),
            0.020,
            0.015,
            (16, 16),
            12,
        ),
        BuiltinSpec(
            "E",
            "double curvature: long panel with a concave stiffener channel",
            (0.820, 0.570, 0.075),
            0.030,
            0.040,
            (16, 10),
            19,
        ),
        BuiltinSpec(
            "F",
            "tall block: flat top, rounded edge and a vertical face",
            (0.300, 0.350, 0.500),
            0.020,
            0.020,
            (12, 20),
            8,
        ),
        BuiltinSpec(
            "cylinder",
            "reference: developable cylinder section (R 300 mm)",
            (0.600, 0.500, 0.120),
            0.030,
            0.010,
            (30, 30),
            6,
        ),
        BuiltinSpec(
            "sphere",
            "reference: spherical cap (R 300 mm)",
            (0.500, 0.500, 0.100),
            0.030,
            0.010,
            (20, 20),
            6,
        ),
    )
}

_BASE = {
    "A": 0.020,
    "B": 0.020,
    "C": 0.020,
    "D": 0.010,
    "E": 0.015,
    "F": 0.0,
    "cylinder": 0.020,
    "sphere": 0.020,
}


def _height_fn(name: str):
    """Return the solid's top ``z = h(x, y)`` in the mold frame as ``(z, dz/dx, dz/dy)``."""
    spec = SPECS[name]
    lx, ly, height = spec.size
    zf = _BASE[name]
    rise = height - zf
    half_x = lx / 2 - spec.flange
    half_y = ly / 2 - spec.flange

    # The extruded profiles (A, B, cylinder) end in vertical faces at the flange, like a
    # profile bonded to a base plate: sloping them down would make them doubly curved.
    def ends(y):
        return (np.abs(y) <= half_y).astype(float)

    if name == "A":

        def fn(x, y):
            g, dg = _bump(x / half_x)
            k = rise * ends(y)
            return zf + k * g, k * dg / half_x, np.zeros_like(y)
    elif name == "B":

        def fn(x, y):
            p, dp = _plateau(x, 0.090, 0.090)
            k = rise * ends(y)
            return zf + k * p, k * dp, np.zeros_like(y)
    elif name == "C":
        a = 0.250

        def fn(x, y):
            r = np.hypot(x, y)
            g, dg = _bump(r / a)
            rs = np.where(r > 1e-12, r, 1.0)
            return zf + rise * g, rise * dg / a * x / rs, rise * dg / a * y / rs
    elif name == "D":

        def fn(x, y):
            gx, dgx = _bump(x / half_x)
            gy, dgy = _bump(y / half_y)
            return (zf + rise * gx * gy, rise * dgx / half_x * gy, rise * gx * dgy / half_y)
    elif name == "E":
        depth, width = 0.020, 0.035

        def fn(x, y):
            px, dpx = _plateau(x, 0.220, 0.160)
            gy, dgy = _bump(y / 0.250)
            ch = np.exp(-((y / width) ** 2))
            dch = -2.0 * y / width**2 * ch
            z = zf + px * (rise * gy - depth * ch)
            dzdx = dpx * (rise * gy - depth * ch)
            dzdy = px * (rise * dgy / 0.250 - depth * dch)
            return z, dzdx, dzdy
    elif name == "F":
        r = 0.040
        y_edge = ly / 2 - r

        def fn(x, y):
            dy = np.clip(y - y_edge, 0.0, r)
            root = np.sqrt(np.maximum(r * r - dy * dy, 1e-18))
            z = np.where(y <= y_edge, height, height - r + root)
            dz = np.where((y > y_edge) & (y < ly / 2), -dy / root, 0.0)
            return z, np.zeros_like(x), dz
    elif name == "cylinder":
        big_r, cap = 0.300, 0.100
        xc = np.sqrt(big_r**2 - (big_r - cap) ** 2)

        def fn(x, y):
            inside = (np.abs(x) < xc) & (np.abs(y) <= half_y)
            root = np.sqrt(np.maximum(big_r**2 - x * x, 1e-18))
            z = np.where(inside, zf + root - (big_r - cap), zf)
            return z, np.where(inside, -x / root, 0.0), np.zeros_like(y)
    elif name == "sphere":
        big_r, cap = 0.300, 0.080
        rc2 = big_r**2 - (big_r - cap) ** 2

        def fn(x, y):
            r2 = x * x + y * y
            inside = r2 < rc2
            root = np.sqrt(np.maximum(big_r**2 - r2, 1e-18))
            z = np.where(inside, zf + root - (big_r - cap), zf)
            return z, np.where(inside, -x / root, 0.0), np.where(inside, -y / root, 0.0)
    else:  # pragma: no cover - SPECS and this table are kept together
        raise KeyError(name)
    return fn


# F's skin runs over the top, round the edge and down the vertical face at y = +ly/2. In a
# frame tilted 45 degrees about x every part of it faces "up", so it is a graph w = g(v):
# u = x, v = (y - z) / sqrt(2) runs over the edge and down, w = (y + z) / sqrt(2) is outward.
_S2 = np.sqrt(0.5)
R_MOLD_SURFACE_F = np.array([[1.0, 0.0, 0.0], [0.0, _S2, _S2], [0.0, -_S2, _S2]])


def _f_profile() -> tuple[np.ndarray, np.ndarray, Rect]:
    spec = SPECS["F"]
    lx, ly, height = spec.size
    r, m = 0.040, spec.flange
    y_edge = ly / 2 - r
    top_y = np.linspace(-ly / 2 - 0.05, y_edge, 200)
    top = np.stack([top_y, np.full_like(top_y, height)], 1)
    ang = np.linspace(np.pi / 2, 0.0, 120)[1:]
    arc = np.stack([y_edge + r * np.cos(ang), height - r + r * np.sin(ang)], 1)
    face_z = np.linspace(height - r, -0.05, 300)[1:]
    face = np.stack([np.full_like(face_z, ly / 2), face_z], 1)
    yz = np.concatenate([top, arc, face])
    v = (yz[:, 0] - yz[:, 1]) * _S2
    w = (yz[:, 0] + yz[:, 1]) * _S2
    v_min = (-ly / 2 + m - height) * _S2  # back edge of the top, less the flange
    v_max = (ly / 2 - m) * _S2  # bottom of the vertical face, less the flange
    return v, w, Rect(-lx / 2 + m, lx / 2 - m, v_min, v_max)


def builtin_surface(name: str) -> tuple[AnalyticHeightField, Surface]:
    """Return ``(solid top height field in the mold frame, drape surface)`` of a built-in."""
    spec = SPECS[name]
    solid = AnalyticHeightField(_height_fn(name))
    if name == "F":
        v, w, rect = _f_profile()
        return solid, Surface(ProfileHeightField(v, w), rect, R_MOLD_SURFACE_F)
    lx, ly, _ = spec.size
    rect = Rect(
        -lx / 2 + spec.flange, lx / 2 - spec.flange, -ly / 2 + spec.flange, ly / 2 - spec.flange
    )
    return solid, Surface(solid, rect)
