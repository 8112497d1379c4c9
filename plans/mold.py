"""Molds: built-in parametric molds and user meshes, validated, with vectorised queries.

The mold frame has its origin at the centre of the mold's base, z up, metres. A mold is a
solid whose top is a height field ``z = h(x, y)``, plus the drapable skin (a
:class:`~plans.surface.Surface`) and a lazily built voxel distance field.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plans import builtin_molds
from plans.distance import DistanceField
from plans.errors import MoldError
from plans.surface import GridHeightField, HeightField, Rect, Surface

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".stl", ".obj", ".ply")
UNITS = {"mm": 1e-3, "m": 1.0}
# A mold outside these overall sizes after unit scaling is almost surely a units mistake.
MIN_SIZE_M, MAX_SIZE_M = 0.02, 5.0
#: Boxes of up to this many voxels get the distance transform of the voxel grid (every
#: built-in mold does, with room to spare); larger ones the height field's own distance.
DENSE_MAX_VOXELS = 12_000_000


@dataclass
class Mold:
    """A mold in its own frame.

    Attributes:
        name: Built-in name or the file's stem.
        description: One line for listings.
        solid: Top of the solid, ``z = h(x, y)`` in the mold frame; the solid fills
            ``0 <= z <= h`` over the footprint.
        surface: The drapable skin (the flange excluded).
        footprint: The solid's extent in x and y, m.
        height_m: Overall height, m.
        flange_m: Width of the bagging margin round the perimeter, m.
        source: ``builtin`` or the mesh file's path.
        undercut: Optional ``(Rect, step, mask)``: grid cells (mask ``(ny, nx)``) where the
            mesh is not a height field (two or more upward skins).
    """

    name: str
    description: str
    solid: HeightField
    surface: Surface
    footprint: Rect
    height_m: float
    flange_m: float
    source: str = "builtin"
    undercut: tuple[Rect, float, np.ndarray] | None = None
    _mesh: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _fields: dict[tuple[float, str], DistanceField] = field(default_factory=dict, repr=False)

    # --- queries --------------------------------------------------------------------------
    def height(self, xy: np.ndarray) -> np.ndarray:
        """Return the top height (n,) of the solid at points ``(n, 2)``; 0 (the table) off it."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        z, _, _ = self.solid.eval(xy[:, 0], xy[:, 1])
        on = self.footprint.contains(xy[:, 0], xy[:, 1])
        return np.where(on, z, 0.0)

    def normal(self, xy: np.ndarray) -> np.ndarray:
        """Return unit outward normals (n, 3) of the top at points ``(n, 2)``; +z off the mold."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        _, zx, zy = self.solid.eval(xy[:, 0], xy[:, 1])
        on = self.footprint.contains(xy[:, 0], xy[:, 1])
        n = np.stack([-zx, -zy, np.ones_like(zx)], axis=1)
        n[~on] = (0.0, 0.0, 1.0)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def distance_field(
        self, resolution: float = 0.005, clearance: float = 0.35, method: str = "auto"
    ) -> DistanceField:
        """Return the signed distance field of the solid (cached per resolution and method).

        Args:
            resolution: Voxel edge, m; at most 5 mm.
            clearance: How far the grid reaches above the mold's top and beyond its sides, m
                (the grasp planner lifts the ply this high at most). Beyond it the field
                grows with the distance to the grid.
            method: ``voxels``: the distance transform of the whole voxel grid;
                ``height_field``: the height field's own distance, layer by layer
                (:meth:`DistanceField.from_height_field`, linear in the voxels, several
                times faster and a fraction of the memory); ``auto``: voxels up to
                ``DENSE_MAX_VOXELS`` voxels, else the height field. Both are exact within
                3 voxels of the surface and within a voxel beyond (the height field's
                closer on average).
        """
        if not 0.0 < resolution <= 0.005 + 1e-12:
            raise ValueError("distance-field resolution must be in (0, 5 mm]")
        if method not in ("auto", "voxels", "height_field"):
            raise ValueError(f"unknown distance-field method '{method}'")
        fp = self.footprint
        side = min(clearance, 0.15)

        # Voxel centres at whole multiples of the resolution, so that a mold symmetric about
        # an axis is rasterised symmetrically: with an accumulated arange the profile ends of
        # mold B (|y| <= 90 mm) fell a voxel apart on its two sides.
        def axis(lo: float, hi: float) -> np.ndarray:
            return resolution * np.arange(
                np.floor(lo / resolution + 1e-9), np.ceil(hi / resolution - 1e-9) + 1.0
            )

        xs = axis(fp.u_min - side, fp.u_max + side)
        ys = axis(fp.v_min - side, fp.v_max + side)
        zs = np.arange(-2 * resolution, self.height_m + clearance + resolution, resolution)
        if method == "auto":
            small = len(xs) * len(ys) * len(zs) <= DENSE_MAX_VOXELS
            method = "voxels" if small else "height_field"
        cached = self._fields.get((resolution, method))
        if cached is not None:
            return cached
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        on = fp.contains(gx, gy)
        top = np.where(on, self.solid.eval(gx, gy)[0], 0.0)
        origin = np.array([xs[0], ys[0], zs[0]])
        exact = self._signed_distance_fn(0.5 * resolution)
        if method == "voxels":
            # The table under the mold is solid too: the ply must not pass under the flange.
            occupied = (zs[None, None, :] <= top[:, :, None]) | (zs <= 0.0)
            df = DistanceField.from_occupancy(occupied, origin, resolution, exact=exact,
                                              floor_z=0.0)  # fmt: skip
        else:
            df = DistanceField.from_height_field(top, origin, resolution, len(zs), exact,
                                                 floor_z=0.0)  # fmt: skip
        self._fields[(resolution, method)] = df
        return df

    def _signed_distance_fn(self, step: float):
        """The solid's signed distance (positive outside), from its boundary sampled every ``step``.

        The solid is the height field over the footprint with the table (z <= 0) under it. Its
        boundary is sampled on the top, the four side walls and any vertical face inside the
        footprint, with outward normals; a query takes the nearest sample and the distance to
        its tangent plane, which is exact for a plane and second order in ``step`` on a curved
        face (6 um from the analytic sphere at 2.5 mm), or the distance to the sample itself
        where the point lies beyond an edge. The table top off the footprint is exact. The
        sign is that of the solid's own inside test, not of a rasterised occupancy.
        """
        from scipy.spatial import cKDTree

        fp = self.footprint
        us = np.linspace(fp.u_min, fp.u_max, int(np.ceil((fp.u_max - fp.u_min) / step)) + 1)
        vs = np.linspace(fp.v_min, fp.v_max, int(np.ceil((fp.v_max - fp.v_min) / step)) + 1)
        U, V = np.meshgrid(us, vs, indexing="ij")
        z, zx, zy = self.solid.eval(U, V)
        pts = [np.stack([U, V, z], axis=-1).reshape(-1, 3)]
        nrm = np.stack([-zx, -zy, np.ones_like(z)], axis=-1).reshape(-1, 3)
        nrms = [nrm / np.linalg.norm(nrm, axis=1, keepdims=True)]
        edges = (
            (us, np.full_like(us, fp.v_min), (0.0, -1.0)),
            (us, np.full_like(us, fp.v_max), (0.0, 1.0)),
            (np.full_like(vs, fp.u_min), vs, (-1.0, 0.0)),
            (np.full_like(vs, fp.u_max), vs, (1.0, 0.0)),
        )
        # Vertical faces inside the footprint (the extruded profiles end in one above the base
        # plate): where two neighbouring top samples differ by more than the sampling allows,
        # the step is found by bisection along the segment and sampled down its height.
        for axis in (0, 1):
            a = [slice(None, -1) if k == axis else slice(None) for k in range(2)]
            b = [slice(1, None) if k == axis else slice(None) for k in range(2)]
            za, zb = z[tuple(a)], z[tuple(b)]
            jump = np.abs(za - zb) > 4.0 * step
            if not jump.any():
                continue
            pa = np.stack([U[tuple(a)][jump], V[tuple(a)][jump]], axis=1)
            pb = np.stack([U[tuple(b)][jump], V[tuple(b)][jump]], axis=1)
            z_a, z_b = za[jump], zb[jump]
            lo, hi = np.zeros(len(pa)), np.ones(len(pa))
            for _ in range(12):  # to step / 4096
                mid = 0.5 * (lo + hi)
                q = pa + mid[:, None] * (pb - pa)
                zq = self.solid.eval(q[:, 0], q[:, 1])[0]
                like_a = np.abs(zq - z_a) <= np.abs(zq - z_b)
                lo, hi = np.where(like_a, mid, lo), np.where(like_a, hi, mid)
            foot = pa + (0.5 * (lo + hi))[:, None] * (pb - pa)
            z_lo, z_hi = np.minimum(z_a, z_b), np.maximum(z_a, z_b)
            k = np.maximum(np.ceil((z_hi - z_lo) / step).astype(int), 1)
            t = np.concatenate(
                [
                    np.linspace(l0, h0, n, endpoint=False)
                    for l0, h0, n in zip(z_lo, z_hi, k, strict=True)
                ]
            )
            out = np.zeros((len(pa), 3))
            out[:, axis] = np.where(z_a > z_b, 1.0, -1.0)  # from the high side to the low
            pts.append(np.column_stack([np.repeat(foot, k, axis=0), t]))
            nrms.append(np.repeat(out, k, axis=0))
        for eu, ev, (nx, ny) in edges:
            ez = self.solid.eval(eu, ev)[0]
            k = np.maximum(np.ceil(ez / step).astype(int), 1)
            t = np.concatenate(
                [np.linspace(0.0, h, n, endpoint=False) for h, n in zip(ez, k, strict=True)]
            )
            pts.append(np.column_stack([np.repeat(eu, k), np.repeat(ev, k), t]))
            nrms.append(np.tile([nx, ny, 0.0], (int(k.sum()), 1)))
        samples, normals = np.concatenate(pts), np.concatenate(nrms)
        tree = cKDTree(samples)

        def fn(p: np.ndarray) -> np.ndarray:
            p = np.asarray(p, dtype=float).reshape(-1, 3)
            dist, j = tree.query(p, workers=-1)
            rel = p - samples[j]
            along = np.sum(rel * normals[j], axis=1)
            lateral = np.linalg.norm(rel - along[:, None] * normals[j], axis=1)
            # The tangent plane where the sample is the foot point (to within the sampling),
            # the sample itself beyond an edge or a corner.
            mag = np.where(lateral <= step, np.abs(along), dist)
            on = fp.contains(p[:, 0], p[:, 1])
            top = np.where(on, self.solid.eval(p[:, 0], p[:, 1])[0], 0.0)
            inside = (on & (p[:, 2] <= top)) | (p[:, 2] <= 0.0)
            # The table's top, off the footprint.
            mag = np.where(~on, np.minimum(mag, np.abs(p[:, 2])), mag)
            return np.where(inside, -mag, mag)

        return fn

    def check_height_field_under(self, p_mold: np.ndarray) -> None:
        """Raise :class:`MoldError` if any point ``(n, 3)`` lies over an undercut of the mesh."""
        if self.undercut is None:
            return
        rect, step, mask = self.undercut
        p = np.asarray(p_mold, dtype=float).reshape(-1, 3)
        i = np.clip(np.round((p[:, 0] - rect.u_min) / step).astype(int), 0, mask.shape[1] - 1)
        j = np.clip(np.round((p[:, 1] - rect.v_min) / step).astype(int), 0, mask.shape[0] - 1)
        bad = mask[j, i]
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise MoldError(
                f"mold '{self.name}' is not a height field under the ply (undercut near "
                f"x={p[k, 0] * 1e3:.0f} mm, y={p[k, 1] * 1e3:.0f} mm): a ply cannot be draped "
                "into an overhang; remove the undercut or move the ply off it"
            )

    # --- mesh -------------------------------------------------------------------------------
    def mesh_arrays(self, step: float = 0.0025) -> tuple[np.ndarray, np.ndarray]:
        """Return a closed triangle mesh ``(vertices (n, 3) m, faces (m, 3))`` of the solid.

        For a mesh-file mold this is a re-meshed height field, not the file's triangles.
        """
        if self._mesh is None:
            self._mesh = heightfield_solid_mesh(self, step)
        return self._mesh

    def summary(self) -> dict:
        """Return a JSON-friendly description (mm)."""
        fp = self.footprint
        return {
            "name": self.name,
            "description": self.description,
            "length_mm": round((fp.u_max - fp.u_min) * 1e3, 1),
            "width_mm": round((fp.v_max - fp.v_min) * 1e3, 1),
            "height_mm": round(self.height_m * 1e3, 1),
            "flange_mm": round(self.flange_m * 1e3, 1),
            "source": self.source,
        }


def heightfield_solid_mesh(mold: Mold, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate the solid ``0 <= z <= h(x, y)`` over the footprint into a closed mesh."""
    fp = mold.footprint
    nx = max(2, int(math.ceil((fp.u_max - fp.u_min) / step)) + 1)
    ny = max(2, int(math.ceil((fp.v_max - fp.v_min) / step)) + 1)
    xs = np.linspace(fp.u_min, fp.u_max, nx)
    ys = np.linspace(fp.v_min, fp.v_max, ny)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    z, _, _ = mold.solid.eval(gx, gy)
    top = np.stack([gx, gy, z], -1).reshape(-1, 3)
    bottom = np.stack([gx, gy, np.zeros_like(z)], -1).reshape(-1, 3)
    verts = np.concatenate([top, bottom])
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    quads_top = np.stack([a, b, c, d], -1).reshape(-1, 4)
    tris_top = np.concatenate([quads_top[:, [0, 1, 2]], quads_top[:, [0, 2, 3]]])
    off = nx * ny
    tris_bot = tris_top[:, ::-1] + off
    # Side walls: walk the perimeter counter-clockwise seen from above.
    ring = np.concatenate([idx[:, 0], idx[-1, 1:], idx[-2::-1, -1], idx[0, -2:0:-1]])
    nxt = np.roll(ring, -1)
    walls = np.concatenate(
        [np.stack([ring, ring + off, nxt + off], 1), np.stack([ring, nxt + off, nxt], 1)]
    )
    faces = np.concatenate([tris_top, tris_bot, walls]).astype(np.int64)
    return verts, faces


# --- built-ins -----------------------------------------------------------------------------
def builtin_names() -> list[str]:
    """Names of the built-in molds, in listing order."""
    return list(builtin_molds.SPECS)


def builtin(name: str) -> Mold:
    """Return the built-in mold ``name`` (case-insensitive for A-F)."""
    key = name.upper() if name.upper() in "ABCDEF" and len(name) == 1 else name.lower()
    spec = builtin_molds.SPECS.get(key)
    if spec is None:
        raise MoldError(
            f"unknown built-in mold '{name}'; choose one of {', '.join(builtin_names())} "
            "(or give a mesh file)"
        )
    solid, surface = builtin_molds.builtin_surface(key)
    lx, ly, h = spec.size
    return Mold(
        name=spec.name,
        description=spec.description,
        solid=solid,
        surface=surface,
        footprint=Rect(-lx / 2, lx / 2, -ly / 2, ly / 2),
        height_m=h,
        flange_m=spec.flange,
    )


# --- mesh files ------------------------------------------------------------------------------
def load_mesh_mold(
    path: str | Path,
    units: str = "mm",
    flange_m: float = 0.0,
    resolution: float = 0.001,
) -> Mold:
    """Load a mold from an STL, OBJ or PLY file and validate it.

    The mesh is moved so that the centre of its base (bounding box centre in x and y, its
    lowest point in z) is the mold origin. Its top is resampled on a grid of ``resolution``
    and interpolated by a bicubic spline.

    Raises:
        MoldError: missing or unreadable file, not a mesh, non-finite or degenerate geometry,
            a size that suggests the wrong ``units``.
    """
    import trimesh  # deferred: trimesh pulls in much that built-in molds never need

    p = Path(path)
    if units not in UNITS:
        raise MoldError(f"unknown mold units '{units}'; use one of: {', '.join(UNITS)}")
    if not p.is_file():
        raise MoldError(f"mold file '{p}' not found")
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise MoldError(
            f"mold file '{p}' is not a mesh: expected one of {', '.join(MESH_SUFFIXES)}"
        )
    try:
        loaded = trimesh.load(p, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for a corrupt file
        raise MoldError(f"cannot read mold file '{p}' as a mesh: {exc}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MoldError(f"mold file '{p}' holds no triangles")
    verts = np.asarray(loaded.vertices, dtype=float)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    if not np.isfinite(verts).all():
        raise MoldError(f"mold file '{p}' has non-finite (NaN or infinite) vertex coordinates")
    verts = verts * UNITS[units]
    tri = verts[faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not (areas > 1e-14).any():
        raise MoldError(f"mold file '{p}' is degenerate: every triangle has zero area")
    lo, hi = verts.min(0), verts.max(0)
    ext = hi - lo
    if ext.max() < MIN_SIZE_M or ext.max() > MAX_SIZE_M:
        raise MoldError(
            f"mold file '{p}' is {ext[0] * 1e3:.4g} x {ext[1] * 1e3:.4g} x {ext[2] * 1e3:.4g} mm "
            f"read in '{units}', outside {MIN_SIZE_M * 1e3:.0f} mm to {MAX_SIZE_M:.0f} m: "
            "check the units"
        )
    if min(ext[0], ext[1]) < 1e-3:
        raise MoldError(f"mold file '{p}' is degenerate: it has no extent in x or y")
    shift = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    tri = verts[faces[areas > 1e-14]] - shift
    lo, hi = lo - shift, hi - shift
    footprint = Rect(lo[0], hi[0], lo[1], hi[1])
    step = max(resolution, max(ext[0], ext[1]) / 2000.0)
    # STL stores every triangle's own corners; merge them before asking if the mesh is closed.
    closed = bool(trimesh.Trimesh(verts, faces, process=True).is_watertight)
    top, layers, grid_rect = rasterize_top(tri, footprint, step)
    if np.isnan(top).all():
        raise MoldError(f"mold file '{p}' has no upward-facing surface")
    # Off the mesh the solid has no top: fill with the table so the spline stays bounded.
    filled = np.where(np.isnan(top), 0.0, top)
    solid = GridHeightField(grid_rect.u_min, grid_rect.v_min, step, filled)
    undercut = layers > (2 if closed else 1)
    f = flange_m
    if 2 * f >= min(ext[0], ext[1]):
        raise MoldError(f"flange of {f * 1e3:.0f} mm leaves no drapable area on '{p.name}'")
    drapable = Rect(lo[0] + f, hi[0] - f, lo[1] + f, hi[1] - f)
    log.info("loaded mold %s: %d triangles, grid %s at %.1f mm", p, len(tri), top.shape, step * 1e3)
    return Mold(
        name=p.stem,
        description=f"mesh {p.name} ({len(tri)} triangles)",
        solid=solid,
        surface=Surface(solid, drapable),
        footprint=footprint,
        height_m=float(hi[2]),
        flange_m=f,
        source=str(p),
        undercut=(grid_rect, step, undercut) if undercut.any() else None,
    )


def rasterize_top(
    tri: np.ndarray, footprint: Rect, step: float, chunk: int = 4_000_000
) -> tuple[np.ndarray, np.ndarray, Rect]:
    """Sample a triangle soup on a regular grid of vertical lines.

    Args:
        tri: Triangles (m, 3, 3), m.
        footprint: The grid's extent.
        step: Grid spacing, m.
        chunk: Upper bound on (triangle, cell) pairs processed at once (memory).

    Returns:
        ``(top, layers, rect)``: ``top (ny, nx)`` the highest crossing of each vertical line
        (NaN where none), ``layers (ny, nx)`` the number of distinct crossings, and the grid's
        rectangle (cell centres at its corners).
    """
    nx = int(math.floor((footprint.u_max - footprint.u_min) / step)) + 1
    ny = int(math.floor((footprint.v_max - footprint.v_min) / step)) + 1
    x0, y0 = footprint.u_min, footprint.v_min
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    # Vertical triangles cover no vertical line (to first order); skip them.
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    keep = np.abs(den) > 1e-16
    a, b, c, den = a[keep], b[keep], c[keep], den[keep]
    xy = np.stack([a[:, :2], b[:, :2], c[:, :2]], 1)
    i0 = np.clip(np.ceil((xy[:, :, 0].min(1) - x0) / step - 1e-9).astype(int), 0, nx - 1)
    i1 = np.clip(np.floor((xy[:, :, 0].max(1) - x0) / step + 1e-9).astype(int), 0, nx - 1)
    j0 = np.clip(np.ceil((xy[:, :, 1].min(1) - y0) / step - 1e-9).astype(int), 0, ny - 1)
    j1 = np.clip(np.floor((xy[:, :, 1].max(1) - y0) / step + 1e-9).astype(int), 0, ny - 1)
    wi = np.maximum(i1 - i0 + 1, 0)
    wj = np.maximum(j1 - j0 + 1, 0)
    count = wi * wj
    cells: list[np.ndarray] = []
    zvals: list[np.ndarray] = []
    starts = np.concatenate([[0], np.cumsum(count)])
    t = 0
    while t < len(count):
        # Take as many triangles as fit in one chunk of (triangle, cell) pairs.
        t_end = int(np.searchsorted(starts, starts[t] + chunk, side="right")) - 1
        t_end = max(t_end, t + 1)
        sl = slice(t, t_end)
        n_pairs = count[sl]
        tid = np.repeat(np.arange(t, t_end), n_pairs)
        local = np.arange(n_pairs.sum()) - np.repeat(starts[sl] - starts[t], n_pairs)
        ci = i0[tid] + local % wi[tid]
        cj = j0[tid] + local // wi[tid]
        px = x0 + ci * step
        py = y0 + cj * step
        l1 = (
            (b[tid, 1] - c[tid, 1]) * (px - c[tid, 0]) + (c[tid, 0] - b[tid, 0]) * (py - c[tid, 1])
        ) / den[tid]
        l2 = (
            (c[tid, 1] - a[tid, 1]) * (px - c[tid, 0]) + (a[tid, 0] - c[tid, 0]) * (py - c[tid, 1])
        ) / den[tid]
        l3 = 1.0 - l1 - l2
        inside = (l1 >= -1e-9) & (l2 >= -1e-9) & (l3 >= -1e-9)
        z = l1 * a[tid, 2] + l2 * b[tid, 2] + l3 * c[tid, 2]
        cells.append((cj * nx + ci)[inside])
        zvals.append(z[inside])
        t = t_end
    cell = np.concatenate(cells) if cells else np.zeros(0, int)
    zs = np.concatenate(zvals) if zvals else np.zeros(0)
    top = np.full(nx * ny, np.nan)
    layers = np.zeros(nx * ny, dtype=np.int32)
    if len(cell):
        order = np.lexsort((zs, cell))
        cell, zs = cell[order], zs[order]
        first = np.ones(len(cell), dtype=bool)
        # A line through a shared edge or vertex hits several triangles at the same height;
        # those count once.
        first[1:] = (cell[1:] != cell[:-1]) | (np.diff(zs) > 1e-6)
        np.add.at(layers, cell[first], 1)
        last = np.ones(len(cell), dtype=bool)
        last[:-1] = cell[1:] != cell[:-1]
        top[cell[last]] = zs[last]
    rect = (
        Rect(x0, x0 + (nx - 1) * step, y0, y0 + (ny - 1) * step)
        if nx > 1 and ny > 1
        else (footprint)
    )
    return top.reshape(ny, nx), layers.reshape(ny, nx), rect
