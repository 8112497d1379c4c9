#!/usr/bin/env python3
"""Fit the iiwa 14's collision spheres to the links' collision hulls; write the table module.

PyBullet collides each moving link as the convex hull of its mesh, so the planners' spheres
must contain those hulls for a planned clearance to be a lower bound on the emulated one.

Per link, a greedy set cover of points on the hull's surface (its vertices plus an even
sample) by spheres centred on an interior grid. A sphere's radius is bounded, face by face, by
how far it may bulge past that face's plane: ``bulge`` in general, more through a face whose
outside lies inside a neighbouring link's hull at every angle of the joint between them (a
bulge there goes into the neighbour's housing and cannot touch anything the neighbour would
not), and through the base's sole (into the table it stands on). After the cover, every
radius shrinks to the farthest point it alone has to cover, plus ``pad`` for the gaps between
samples.

Run it from the repository root; it rewrites ``plans/robot/iiwa14_spheres.py``:

    .venv/bin/python tools/fit_arm_spheres.py [--bulge-mm 30] [--wrist-bulge-mm 20] [--pad-mm 1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from plans.robot.model import N_JOINTS, Iiwa14, default_urdf_path  # noqa: E402

OUT = ROOT / "plans" / "robot" / "iiwa14_spheres.py"
GRID_M = 0.008  # candidate centres' spacing
SURFACE_SAMPLES = 3000  # hull surface points per link (~6-9 mm apart)
JOINT_SAMPLES = 12  # angles of a shared joint at which a neighbour must shield a face
SHIELD_STEPS_M = np.arange(0.005, 0.0601, 0.005)
WRIST_FIRST_LINK = 5  # links 5-7 get the wrist's bulge
TABLE_BULGE_M = 0.1  # through the base's sole, into the table


def _hull(link: int) -> trimesh.Trimesh:
    mesh = trimesh.load(Path(default_urdf_path()).parent / "meshes" / f"link_{link}.stl")
    return mesh.convex_hull


def _planes(h: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    n = np.asarray(h.face_normals)
    return n, np.einsum("ij,ij->i", n, h.triangles[:, 0])


def _inside(h: trimesh.Trimesh, X: np.ndarray) -> np.ndarray:
    n, d = _planes(h)
    return np.all(X @ n.T <= d[None], axis=1)


def _shielded(robot: Iiwa14, hulls: dict, link: int, X: np.ndarray) -> np.ndarray:
    """Whether points ``X`` (link frame) lie in a neighbour's hull at every shared-joint angle."""
    out = np.zeros(len(X), dtype=bool)
    for other, joint in ((link - 1, link - 1), (link + 1, link)):
        if other < 0 or other > N_JOINTS:
            continue
        always = np.ones(len(X), dtype=bool)
        lim = robot.limits.q_max[joint]
        for a in np.linspace(-lim, lim, JOINT_SAMPLES):
            q = np.zeros(N_JOINTS)
            q[joint] = a
            T = robot.fk_links(q)
            T_other_link = np.linalg.inv(T[other]) @ T[link]
            always &= _inside(hulls[other], X @ T_other_link[:3, :3].T + T_other_link[:3, 3])
        out |= always
    return out


def fit_link(robot: Iiwa14, hulls: dict, link: int, bulge_m: float, pad_m: float):
    """Return centres (k, 3) and radii (k,) covering link ``link``'s hull."""
    h = hulls[link]
    n, d = _planes(h)
    allow = np.full(len(n), bulge_m)
    centres = np.asarray(h.triangles_center)
    for step in SHIELD_STEPS_M:  # a shielded face may be bulged through by the shield's depth
        ok = _shielded(robot, hulls, link, centres + step * n)
        allow = np.where(ok, np.maximum(allow, step + bulge_m), allow)
    if link == 0:  # the base stands on the table: below its sole is solid anyway
        sole = (n[:, 2] < -0.99) & (np.abs(centres[:, 2] - h.bounds[0, 2]) < 1e-3)
        allow[sole] = TABLE_BULGE_M
    P = np.concatenate(
        [h.vertices, trimesh.sample.sample_surface_even(h, SURFACE_SAMPLES, seed=0)[0]]
    )
    lo, hi = h.bounds
    axes = [np.arange(lo[k] + GRID_M / 2, hi[k], GRID_M) for k in range(3)]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    depth = d[None] - G @ n.T
    inner = depth.min(axis=1) > 0.0
    G, depth = G[inner], depth[inner]
    R = (depth + allow[None]).min(axis=1)
    covers = np.linalg.norm(P[None] - G[:, None], axis=2) <= R[:, None]
    left = np.ones(len(P), dtype=bool)
    picked: list[int] = []
    while left.any():
        k = int(np.argmax(covers[:, left].sum(axis=1)))
        picked.append(k)
        left &= ~covers[k]
    # Greedy picks early spheres whose points later ones cover as well: drop those.
    chosen = covers[picked]
    alive = np.ones(len(picked), dtype=bool)
    for j in np.argsort(chosen.sum(axis=1)):
        alive[j] = False
        if not np.all(chosen[alive].any(axis=0)):
            alive[j] = True
    c, r = G[picked][alive], R[picked][alive]
    gap = np.linalg.norm(P[:, None] - c[None], axis=2) - r[None]
    owner = np.argmin(gap, axis=1)
    r_tight = np.array(
        [np.linalg.norm(P[owner == j] - c[j], axis=1).max() if np.any(owner == j) else 0.0
         for j in range(len(c))]  # fmt: skip
    )
    used = r_tight > 0.0
    return c[used], r_tight[used] + pad_m


def main() -> None:
    """Fit every link and write the table module."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bulge-mm", type=float, default=30.0)
    ap.add_argument("--wrist-bulge-mm", type=float, default=20.0,
                    help="bulge of links 5-7, which work closest to the mold")  # fmt: skip
    ap.add_argument("--pad-mm", type=float, default=1.0)
    a = ap.parse_args()
    robot = Iiwa14()
    hulls = {i: _hull(i) for i in range(N_JOINTS + 1)}
    rows = []
    for link in range(N_JOINTS + 1):
        bulge = a.wrist_bulge_mm if link >= WRIST_FIRST_LINK else a.bulge_mm
        c, r = fit_link(robot, hulls, link, bulge * 1e-3, a.pad_mm * 1e-3)
        order = np.lexsort((c[:, 1], c[:, 0], c[:, 2]))
        rows += [(link, *np.round(c[k], 4), round(float(r[k]), 4)) for k in order]
        print(f"link {link}: {len(r)} spheres, radii {r.min() * 1e3:.0f}-{r.max() * 1e3:.0f} mm")
    body = "\n".join(f"    ({i}, {x:.4f}, {y:.4f}, {z:.4f}, {rr:.4f})," for i, x, y, z, rr in rows)
    OUT.write_text(
        '"""Collision spheres of the LBR iiwa 14 R820 links, fitted to the emulator\'s hulls.\n\n'
        "Generated by ``tools/fit_arm_spheres.py --bulge-mm "
        f"{a.bulge_mm:g} --wrist-bulge-mm {a.wrist_bulge_mm:g} --pad-mm {a.pad_mm:g}``;\n"
        "do not edit by hand.\n"
        "Each row: link (0 = base .. 7), centre x, y, z in that link's frame (m), radius (m).\n"
        '"""\n\n'
        f"BULGE_M = {a.bulge_mm * 1e-3:g}\n"
        f"WRIST_BULGE_M = {a.wrist_bulge_mm * 1e-3:g}  # links {WRIST_FIRST_LINK}-7\n\n"
        f"IIWA14_SPHERES = (\n{body}\n)\n"
    )
    print(f"wrote {OUT.relative_to(ROOT)}: {len(rows)} spheres")


if __name__ == "__main__":
    main()
