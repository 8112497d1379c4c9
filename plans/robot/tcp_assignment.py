"""TCP assignment along a path (paper Sec. 7.6, Eq. 6): shortest path through a layered DAG.

Each waypoint is a layer; each node a roller TCP candidate (optionally tilted within the
tolerance cone). It picks TCPs only; it does not solve IK or decide reachability.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plans.errors import InfeasibleError, LayupError
from plans.robot.se3 import angle_between, invert, rot_y
from plans.robot.spheres import DistanceField
from plans.robot.tools import ToolSpheres

COLLISION_COST = 1e6  # "a very high cost": far above any sum of angles along a path


@dataclass(frozen=True)
class TcpAssignment:
    """The chosen TCP per waypoint.

    Attributes:
        candidate: index into the TCP candidates for each waypoint, shape (n,).
        tilt_rad: rotation about the waypoint y axis within the tolerance cone, shape (n,).
        T_flange_tcp: the chosen TCP of each waypoint, shape (n, 4, 4).
        T_mold_flange: the resulting flange pose at each waypoint, shape (n, 4, 4).
        cost: total path cost (rad, plus COLLISION_COST per colliding node used).
        collision_free: no chosen node collides with the mold.
    """

    candidate: np.ndarray
    tilt_rad: np.ndarray
    T_flange_tcp: np.ndarray
    T_mold_flange: np.ndarray
    cost: float
    collision_free: bool

    def __post_init__(self) -> None:
        n = len(self.candidate)
        shapes_ok = (
            self.tilt_rad.shape == (n,)
            and self.T_flange_tcp.shape == (n, 4, 4)
            and self.T_mold_flange.shape == (n, 4, 4)
        )
        if not shapes_ok:
            raise LayupError("TCP assignment arrays must agree in length")


def flange_poses(
    T_mold_waypoints: np.ndarray, T_flange_tcps: np.ndarray, tilts_rad: np.ndarray
) -> np.ndarray:
    """Return flange poses for every waypoint, TCP and tilt: shape (n, k, t, 4, 4).

    The TCP frame is put on the waypoint frame rotated by the tilt about its y axis (the
    roller's 1-axis tolerance), and the flange follows rigidly.
    """
    tilt_T = np.zeros((len(tilts_rad), 4, 4))
    for i, a in enumerate(tilts_rad):
        tilt_T[i, :3, :3] = rot_y(float(a))
        tilt_T[i, 3, 3] = 1.0
    T_tcp_flange = invert(T_flange_tcps)  # (k, 4, 4)
    T_wp_tilt = np.einsum("nij,tjk->ntik", T_mold_waypoints, tilt_T)
    return np.einsum("ntij,kjl->nktil", T_wp_tilt, T_tcp_flange)


def assign_tcps(
    T_mold_waypoints: np.ndarray,
    T_flange_tcps: np.ndarray,
    tilts_rad: np.ndarray | None = None,
    up_mold: np.ndarray | None = None,
    change_weight: float = 1.0,
    field: DistanceField | None = None,
    tool_spheres: ToolSpheres | None = None,
    clearance_m: float = 0.0,
    require_collision_free: bool = False,
    node_penalty: np.ndarray | None = None,
) -> TcpAssignment:
    """Choose a TCP per waypoint minimising flange tilt from vertical and flange reorientation.

    Node cost is the angle between the flange z axis and straight down (``-up_mold``);
    an edge adds ``change_weight`` times the angle the flange z axis turns between the two
    waypoints. A node whose tool spheres come closer than ``clearance_m`` to the mold (contact
    spheres: closer than 0) costs ``COLLISION_COST``. Solved exactly by dynamic programming
    over the layers (the DAG of Fig. 28), vectorised over candidate pairs.

    Args:
        T_mold_waypoints: waypoint frames in the mold frame, (n, 4, 4); z into the surface.
        T_flange_tcps: TCP candidates, (k, 4, 4).
        tilts_rad: tilts about the waypoint y axis to try per candidate (default: 0 only).
        up_mold: the vertical in the mold frame (default +z).
        change_weight: weight of the flange reorientation between consecutive waypoints.
        field: the mold's distance field, for tool-mold collision.
        tool_spheres: the tool's spheres in the flange frame (with ``field``).
        clearance_m: clearance required of non-contact tool spheres (m).
        require_collision_free: raise :class:`InfeasibleError` if every path collides.
        node_penalty: extra cost of each node, (n, k * t) in candidate-major order (e.g. for
            orientations a capability map rejects at a given placement).

    Returns:
        The optimal assignment.
    """
    T_wp = np.asarray(T_mold_waypoints, dtype=float)
    T_c = np.asarray(T_flange_tcps, dtype=float)
    if T_wp.ndim != 3 or T_wp.shape[1:] != (4, 4) or len(T_wp) == 0:
        raise LayupError("T_mold_waypoints must have shape (n, 4, 4) with n >= 1")
    if T_c.ndim != 3 or T_c.shape[1:] != (4, 4) or len(T_c) == 0:
        raise LayupError("T_flange_tcps must have shape (k, 4, 4) with k >= 1")
    if (field is None) != (tool_spheres is None):
        raise LayupError("collision costs need both a distance field and the tool spheres")
    if change_weight < 0.0:
        raise LayupError(f"change_weight must be >= 0, got {change_weight}")
    tilts = np.zeros(1) if tilts_rad is None else np.asarray(tilts_rad, dtype=float).ravel()
    up = np.array([0.0, 0.0, 1.0]) if up_mold is None else np.asarray(up_mold, dtype=float)
    up = up / np.linalg.norm(up)
    n, k, t = len(T_wp), len(T_c), len(tilts)

    T_f = flange_poses(T_wp, T_c, tilts).reshape(n, k * t, 4, 4)
    z_f = T_f[..., :3, 2]  # (n, m, 3)
    node = angle_between(z_f, -up)  # (n, m)
    colliding = np.zeros_like(node, dtype=bool)
    if field is not None:
        c = np.einsum("nmij,sj->nmsi", T_f[..., :3, :3], tool_spheres.centers_flange)
        c = c + T_f[..., None, :3, 3]
        d = np.asarray(field.distance(c.reshape(-1, 3)), dtype=float).reshape(c.shape[:3])
        need = np.where(tool_spheres.contact, 0.0, clearance_m)
        colliding = np.any(d - tool_spheres.radii < need, axis=2)
    node = node + COLLISION_COST * colliding
    if node_penalty is not None:
        node = node + np.asarray(node_penalty, dtype=float).reshape(n, k * t)

    # Dynamic programming over layers; back pointers recover the path.
    best = node[0].copy()
    back = np.zeros((n, k * t), dtype=int)
    for i in range(1, n):
        change = angle_between(z_f[i - 1][:, None, :], z_f[i][None, :, :])  # (m_prev, m)
        total = best[:, None] + change_weight * change
        back[i] = np.argmin(total, axis=0)
        best = total[back[i], np.arange(k * t)] + node[i]
    last = int(np.argmin(best))
    path = np.empty(n, dtype=int)
    path[-1] = last
    for i in range(n - 1, 0, -1):
        path[i - 1] = back[i, path[i]]
    cost = float(best[last])
    collision_free = not bool(np.any(colliding[np.arange(n), path]))
    if require_collision_free and not collision_free:
        bad = np.flatnonzero(colliding.all(axis=1))
        where = f"waypoints {bad.tolist()[:10]} collide with every TCP" if len(bad) else (
            "no collision-free sequence exists"
        )
        raise InfeasibleError(f"TCP assignment: {where}")
    cand, tilt_idx = np.divmod(path, t)
    return TcpAssignment(
        candidate=cand,
        tilt_rad=tilts[tilt_idx],
        T_flange_tcp=T_c[cand],
        T_mold_flange=T_f[np.arange(n), path],
        cost=cost,
        collision_free=collision_free,
    )
