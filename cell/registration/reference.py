"""The CAD reference cloud of a mold: the surfaces a camera above the table can see.

Points and outward normals in the mold frame, sampled on the mold's solid mesh (never its
bottom face). Pure geometry from ``plans.mold``; no camera, no registration.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from cell.registration._cloud import unit, voxel_downsample
from plans.mold import Mold

#: A face whose normal's z component exceeds this faces up: a camera above sees it.
TOP_MIN_NZ = 0.2


@dataclass(frozen=True, eq=False)
class ReferenceCloud:
    """Samples of a mold's visible surfaces in the mold frame.

    Attributes:
        points_mold: Sample points, m, shape (n, 3).
        normals_mold: Unit outward normals, shape (n, 3).
        top: Which samples lie on upward-facing skin (top, flange, slopes), shape (n,); the
            rest are side walls and the vertical steps of extruded profiles, which a camera
            straight above sees edge-on at best.
        spacing_m: Sampling spacing, m (one sample per occupied voxel of this edge).
    """

    points_mold: np.ndarray
    normals_mold: np.ndarray
    top: np.ndarray
    spacing_m: float

    def __post_init__(self) -> None:
        for arr in (self.points_mold, self.normals_mold, self.top):
            arr.setflags(write=False)

    @property
    def top_area_m2(self) -> float:
        """Area of the upward-facing skin as the samples count it, m^2."""
        return float(self.top.sum()) * self.spacing_m**2


def reference_cloud(mold: Mold, spacing_m: float = 0.0025, seed: int = 0) -> ReferenceCloud:
    """Sample the mold's top skin, flange and side walls (not its bottom face).

    Area-uniform random samples on the triangles of ``mold.mesh_arrays()`` (seeded), four
    per ``spacing_m`` square, averaged per voxel of ``spacing_m`` so that the result is
    evenly spread like a voxelised camera cloud. Face normals of the mesh; the walls' point
    outward (the solid mesh is closed and consistently wound).

    Args:
        mold: The mold.
        spacing_m: Voxel edge of the result, m.
        seed: Seed of the area-uniform draw.

    Returns:
        The reference, in the mold frame.
    """
    if not spacing_m > 0:
        raise ValueError(f"spacing_m must be positive, got {spacing_m}")
    verts, faces = mold.mesh_arrays()
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = unit(cross)
    keep = (normal[:, 2] > -0.5) & (area > 0)  # the bottom face rests on the table
    tri, area, normal = tri[keep], area[keep], normal[keep]
    rng = np.random.default_rng(seed)
    n = int(np.ceil(4.0 * area.sum() / spacing_m**2))
    face = rng.choice(len(tri), size=n, p=area / area.sum())
    a, b = rng.random(n), rng.random(n)
    flip = a + b > 1.0
    a, b = np.where(flip, 1.0 - a, a), np.where(flip, 1.0 - b, b)
    t = tri[face]
    pts = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
    nrm = normal[face]
    top = (nrm[:, 2] > TOP_MIN_NZ).astype(float)[:, None]
    pts, nrm, top = voxel_downsample(pts, spacing_m, nrm, top)
    # A voxel on an edge averages the top's and a wall's normals: it counts as top if most
    # of its samples were, and keeps the averaged (bisecting) normal.
    return ReferenceCloud(pts, unit(nrm), top[:, 0] > 0.5, float(spacing_m))


_cache: dict[tuple[int, float], tuple[weakref.ref, ReferenceCloud]] = {}


def cached_reference(mold: Mold, spacing_m: float = 0.0025) -> ReferenceCloud:
    """:func:`reference_cloud` with seed 0, computed once per mold object and spacing."""
    key = (id(mold), float(spacing_m))
    hit = _cache.get(key)
    if hit is not None and hit[0]() is mold:
        return hit[1]
    ref = reference_cloud(mold, spacing_m)
    for k in [k for k, (r, _) in _cache.items() if r() is None]:
        del _cache[k]
    _cache[key] = (weakref.ref(mold), ref)
    return ref
