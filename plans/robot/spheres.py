"""Sphere model of the arm and its tool for collision checks against a mold's distance field.

Spheres are fixed in link frames; world positions come from (batched) forward kinematics. It
only measures clearance; deciding what is acceptable is the caller's (IK's) job.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from plans.errors import LayupError
from plans.robot.iiwa14_spheres import IIWA14_SPHERES
from plans.robot.model import N_JOINTS, Iiwa14, cross3
from plans.robot.tools import Tool, ToolSpheres


@runtime_checkable
class DistanceField(Protocol):
    """Euclidean distance (m) to a mold's surface, queried in the mold frame."""

    def distance(self, p_mold: np.ndarray) -> np.ndarray:
        """Return the distance (n,) of points ``p_mold`` (n, 3) to the surface (0 inside)."""
        ...


@runtime_checkable
class DistanceFieldWithGradient(DistanceField, Protocol):
    """A distance field that can also give its spatial gradient."""

    def gradient(self, p_mold: np.ndarray) -> np.ndarray:
        """Return d distance / d p (n, 3) at ``p_mold`` (n, 3)."""
        ...


def distance_gradient(field: DistanceField, p_mold: np.ndarray, step_m: float = 1e-3) -> np.ndarray:
    """Return the spatial gradient (n, 3) of a distance field at ``p_mold`` (n, 3).

    Uses the field's own ``gradient`` when it has one; a plain sampled field is differenced
    over ``step_m`` in space (a voxel transform's gradient is a sample difference anyway). The
    robot's kinematic derivatives stay analytic either way.
    """
    if isinstance(field, DistanceFieldWithGradient):
        return np.asarray(field.gradient(p_mold), dtype=float).reshape(-1, 3)
    n = len(p_mold)
    offsets = np.concatenate([np.eye(3), -np.eye(3)]) * step_m
    pts = (p_mold[:, None, :] + offsets[None]).reshape(-1, 3)
    d = np.asarray(field.distance(pts), dtype=float).reshape(n, 6)
    return (d[:, :3] - d[:, 3:]) / (2.0 * step_m)


@dataclass(frozen=True)
class SphereSet:
    """Spheres fixed to robot links.

    Attributes:
        link: index of the link carrying each sphere, 0 (base) .. 7 (link 7, which also
            carries the tool), shape (m,).
        centers_link: centres in their link frames (m), shape (m, 3).
        radii: radii (m), shape (m,).
        contact: True for spheres of the tool's working surface (see :class:`ToolSpheres`).
    """

    link: np.ndarray
    centers_link: np.ndarray
    radii: np.ndarray
    contact: np.ndarray

    def __post_init__(self) -> None:
        link = np.asarray(self.link, dtype=int).reshape(-1)
        c = np.asarray(self.centers_link, dtype=float).reshape(-1, 3)
        r = np.asarray(self.radii, dtype=float).reshape(-1)
        k = np.asarray(self.contact, dtype=bool).reshape(-1)
        if not (len(link) == len(c) == len(r) == len(k)):
            raise LayupError("sphere set arrays must have the same length")
        if np.any(link < 0) or np.any(link > N_JOINTS) or np.any(r <= 0.0):
            raise LayupError("sphere links must be 0..7 and radii positive")
        for name, arr in (("link", link), ("centers_link", c), ("radii", r), ("contact", k)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return len(self.radii)

    @staticmethod
    def concat(*sets: SphereSet) -> SphereSet:
        """Join sphere sets."""
        return SphereSet(
            np.concatenate([s.link for s in sets]),
            np.concatenate([s.centers_link for s in sets]),
            np.concatenate([s.radii for s in sets]),
            np.concatenate([s.contact for s in sets]),
        )


def arm_spheres(robot: Iiwa14) -> SphereSet:
    """The spheres that contain each link's collision hull (base .. link 7).

    Fitted offline to the hulls PyBullet collides (``tools/fit_arm_spheres.py``): every hull
    point lies inside a sphere of its link, and a sphere bulges at most ``BULGE_M`` past its
    hull except into a neighbouring link's housing. A clearance computed with them is thus a
    lower bound on the emulated arm's, and at most ~30 mm pessimistic.
    """
    del robot  # one arm model: the table is the LBR iiwa 14 R820's
    rows = np.array(IIWA14_SPHERES, dtype=float)
    link = rows[:, 0].astype(int)
    return SphereSet(link, rows[:, 1:4], rows[:, 4], np.zeros(len(rows), dtype=bool))


def wrist_spheres(robot: Iiwa14, spheres: SphereSet | None = None) -> ToolSpheres:
    """Spheres, in the flange frame, that contain links 6 and 7 for every configuration.

    Link 7 moves with the flange. Link 6 turns about joint 7's axis (the flange's z) relative
    to it, so each link-6 sphere is replaced by one on that axis, at the same height, grown
    by the sphere's distance from the axis: it then contains the link whatever joint 7's
    angle. A TCP choice or cone orientation can therefore be screened against the mold with
    these before any placement exists (Sec. 7.6, 7.7.1), as with the tool. Returned as
    non-contact tool spheres (clearance applies).
    """
    s = spheres if spheres is not None else arm_spheres(robot)
    T_links = robot.fk_links(np.zeros(N_JOINTS))
    T_flange = T_links[N_JOINTS] @ robot.T_link7_flange
    wrist = s.link >= N_JOINTS - 1
    Ts = T_links[s.link[wrist]]
    c = np.einsum("mij,mj->mi", Ts[:, :3, :3], s.centers_link[wrist]) + Ts[:, :3, 3]
    c_flange = (c - T_flange[:3, 3]) @ T_flange[:3, :3]
    off_axis = np.linalg.norm(c_flange[:, :2], axis=1)
    on_axis = np.column_stack([np.zeros((len(c_flange), 2)), c_flange[:, 2]])
    centres = np.where((s.link[wrist] == N_JOINTS)[:, None], c_flange, on_axis)
    radii = s.radii[wrist] + np.where(s.link[wrist] == N_JOINTS, 0.0, off_axis)
    return ToolSpheres(centres, radii, np.zeros(len(radii), dtype=bool))


def with_wrist(tool_spheres: ToolSpheres, robot: Iiwa14) -> ToolSpheres:
    """The tool's spheres and the wrist's (:func:`wrist_spheres`) in one set."""
    w = wrist_spheres(robot)
    return ToolSpheres(
        np.concatenate([tool_spheres.centers_flange, w.centers_flange]),
        np.concatenate([tool_spheres.radii, w.radii]),
        np.concatenate([tool_spheres.contact, w.contact]),
    )


def tool_sphere_set(robot: Iiwa14, tool: Tool) -> SphereSet:
    """Return the tool's spheres as spheres on link 7."""
    s = tool.spheres()
    T = robot.T_link7_flange
    c = s.centers_flange @ T[:3, :3].T + T[:3, 3]
    return SphereSet(np.full(len(s.radii), N_JOINTS), c, s.radii, s.contact)


class SphereModel:
    """Arm (and tool) spheres with their base-frame positions and clearances to a field."""

    def __init__(self, robot: Iiwa14, tool: Tool | None = None, spheres: SphereSet | None = None):
        self.robot = robot
        if spheres is None:
            spheres = arm_spheres(robot)
            if tool is not None:
                spheres = SphereSet.concat(spheres, tool_sphere_set(robot, tool))
        self.spheres = spheres

    def centers(self, q: np.ndarray) -> np.ndarray:
        """Return sphere centres in the base frame at ``q`` (7,): shape (m, 3)."""
        return self._centers_from_links(self.robot.fk_links(np.asarray(q, dtype=float)))

    def _centers_from_links(self, T: np.ndarray) -> np.ndarray:
        Ts = T[self.spheres.link]
        return np.einsum("mij,mj->mi", Ts[:, :3, :3], self.spheres.centers_link) + Ts[:, :3, 3]

    def centers_batch(self, Q: np.ndarray) -> np.ndarray:
        """Return sphere centres in the base frame for every row of ``Q`` (n, 7): (n, m, 3)."""
        T = self.robot.fk_links_batch(Q)[:, self.spheres.link]  # (n, m, 4, 4)
        R, c = T[..., :3, :3], self.spheres.centers_link
        # Column by column: three broadcast products beat einsum's generic loop (3x).
        return R[..., 0] * c[:, 0, None] + R[..., 1] * c[:, 1, None] + R[..., 2] * c[:, 2, None] \
            + T[..., :3, 3]  # fmt: skip

    def clearance_batch(
        self, Q: np.ndarray, field: DistanceField, T_mold_base: np.ndarray
    ) -> np.ndarray:
        """Return signed clearances ``d - r`` (m) of every sphere, shape (n, m).

        ``T_mold_base`` is the robot base's pose in the mold frame (4, 4).
        """
        c = self.centers_batch(Q)
        n, m, _ = c.shape
        p_mold = c.reshape(-1, 3) @ T_mold_base[:3, :3].T + T_mold_base[:3, 3]
        d = np.asarray(field.distance(p_mold), dtype=float).reshape(n, m)
        return d - self.spheres.radii

    def clearance(self, q: np.ndarray, field: DistanceField, T_mold_base: np.ndarray) -> np.ndarray:
        """Return signed clearances ``d - r`` (m) of every sphere at ``q``, shape (m,)."""
        c = self.centers(q)
        p_mold = c @ T_mold_base[:3, :3].T + T_mold_base[:3, 3]
        return np.asarray(field.distance(p_mold), dtype=float) - self.spheres.radii

    def clearance_and_jacobian(
        self, q: np.ndarray, field: DistanceField, T_mold_base: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return clearances (m,) and their derivatives w.r.t. ``q``, shape (m, 7)."""
        T = self.robot.fk_links(np.asarray(q, dtype=float))  # (8, 4, 4)
        c = self._centers_from_links(T)
        R_mb, p_mb = T_mold_base[:3, :3], T_mold_base[:3, 3]
        p_mold = c @ R_mb.T + p_mb
        d = np.asarray(field.distance(p_mold), dtype=float)
        grad_base = distance_gradient(field, p_mold) @ R_mb  # d d / d c, base frame
        z = T[1:, :3, 2]  # joint j+1 axis is link j+1's z axis
        o = T[1:, :3, 3]
        Jc = cross3(z[None, :, :], c[:, None, :] - o[None, :, :])  # (m, 7, 3)
        moved = self.spheres.link[:, None] >= np.arange(1, N_JOINTS + 1)[None, :]
        Jc = Jc * moved[..., None]
        dd_dq = np.einsum("mk,mjk->mj", grad_base, Jc)
        return d - self.spheres.radii, dd_dq
