"""How a gripper approaches a grasp location, and whether its open jaw clears the mold there.

Shared by the grasp planner, which may only choose locations the jaw can reach, and by the
placement of the grasping robots (``plans.placement.tasks.grasp_task``), which must reach them:
both use the same frames, cone and test, so every planned location passes the placement's
check that no robot position could rescue it.

The approach: the jaw along the ply edge, the approach axis pointing into the ply and tilted
down by ``APPROACH_DOWN_RAD`` from horizontal, free to turn about the edge within
``+-CONE_RAD`` (the IK's 1-axis tolerance, Eq. 8). Tool and wrist (links 6-7) move rigidly
with the flange, so the clearance of their spheres to the mold over that cone decides,
independently of where the robot stands, whether a location can be grasped at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plans.grasp._kernel import build_cells, sphere_gaps
from plans.robot.model import Iiwa14
from plans.robot.se3 import rot_z
from plans.robot.spheres import DistanceField, with_wrist
from plans.robot.tcp_assignment import flange_poses
from plans.robot.tools import Gripper

APPROACH_DOWN_RAD = float(np.deg2rad(15.0))
CONE_RAD = float(np.deg2rad(25.0))
# The clearance tool and wrist must keep from the mold; the placement's IK uses the same
# (``plans.placement.exact.IK_CLEARANCE_M``; a test keeps the two equal).
JAW_CLEARANCE_M = 0.003
# What the grasp planner asks on top: the IK finds the clear orientation by local descent, and
# on mold B it missed locations whose best orientation cleared by a fraction of a millimetre.
PLANNING_MARGIN_M = 0.005
# The gripper's jaw runs along its flange x; the IK's 1-axis tolerance keeps a TCP y fixed, so
# the grasp TCP is the gripper TCP turned about z to put its y along the jaw (the ply edge).
_R_GRIPPER_TO_GRASP_TCP = rot_z(-np.pi / 2)


def grasp_tcp(gripper: Gripper | None = None) -> np.ndarray:
    """The grasp TCP in the flange frame (4, 4): the gripper's TCP with its y along the jaw."""
    gripper = gripper or Gripper()
    T = gripper.T_flange_tcp.copy()
    T[:3, :3] = T[:3, :3] @ _R_GRIPPER_TO_GRASP_TCP
    return T


def approach_frames(
    positions: np.ndarray,
    edge_dirs: np.ndarray,
    out_dirs: np.ndarray,
    down_rad: float = APPROACH_DOWN_RAD,
) -> np.ndarray:
    """The cone-centre grasp frames (n, 4, 4) of locations (n, 3) in the mold frame.

    Frame y runs along the edge (``edge_dirs``), z approaches into the ply (against the
    horizontal ``out_dirs``) tilted down by ``down_rad``, orthogonalised against the edge.
    """
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    y = np.asarray(edge_dirs, dtype=float).reshape(-1, 3)
    out = np.asarray(out_dirs, dtype=float).reshape(-1, 3)
    z = -np.cos(down_rad) * out - np.sin(down_rad) * np.array([0.0, 0.0, 1.0])
    z = z - np.sum(z * y, axis=1, keepdims=True) * y
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, 0] = np.cross(y, z)
    T[:, :3, 1] = y
    T[:, :3, 2] = z
    T[:, :3, 3] = p
    return T


@dataclass(frozen=True)
class ConeClearance:
    """The best clearance (m) of tool and wrist to the mold over each waypoint's cone.

    Tool and wrist (links 6-7) move rigidly with the flange, so a waypoint whose every cone
    orientation brings one of their spheres within the IK's clearance fails wherever the
    robot stands: it needs no search to rule out.

    Attributes:
        best_m: per waypoint, the clearance at its best orientation (N,) (m).
        tilt_rad: that orientation's tilt within the cone (N,) (rad).
        part: per waypoint, what limits it there (``finger``, ``gripper body``, ``wrist``).
        tilts: how many orientations were checked over the cone.
        slack_m: how much more a clearance between two checked tilts can be (Lipschitz bound
            of the sphere motion over half a tilt step) (m).
    """

    best_m: np.ndarray
    tilt_rad: np.ndarray
    part: tuple[str, ...]
    tilts: int
    slack_m: float

    def impossible(self, clearance_m: float) -> np.ndarray:
        """Indices of waypoints no orientation of the cone clears by ``clearance_m``."""
        return np.flatnonzero(self.best_m + self.slack_m < clearance_m)


def cone_clearance(
    T_mold_wp: np.ndarray,
    T_flange_tcp: np.ndarray,
    cone_rad: float,
    field: DistanceField,
    tool_spheres,
    parts: tuple[str, ...],
    n_tilts: int = 101,
) -> ConeClearance:
    """Best tool-and-wrist clearance over the whole 1-axis cone of each waypoint (n, 4, 4).

    ``parts`` names what each sphere of ``tool_spheres`` belongs to.
    """
    tilts = np.linspace(-cone_rad, cone_rad, max(2, n_tilts))
    T_f = flange_poses(T_mold_wp, T_flange_tcp[None], tilts).reshape(len(T_mold_wp), -1, 4, 4)
    # (n, t, 3, s) by matmul, then sphere-major: einsum here was half the cost.
    c = np.matmul(T_f[..., :3, :3], tool_spheres.centers_flange.T).swapaxes(-1, -2)
    c = c + T_f[..., None, :3, 3]
    d = np.asarray(field.distance(c.reshape(-1, 3)), dtype=float).reshape(c.shape[:3])
    d = d - tool_spheres.radii
    worst = d.min(axis=2)  # (n, t)
    k = worst.argmax(axis=1)
    n = np.arange(len(T_mold_wp))
    limiting = d[n, k].argmin(axis=1)
    # A sphere moves at most |centre - TCP| per radian of tilt about the TCP's y axis.
    lever = float(np.linalg.norm(tool_spheres.centers_flange - T_flange_tcp[:3, 3], axis=1).max())
    return ConeClearance(
        best_m=worst[n, k],
        tilt_rad=tilts[k],
        part=tuple(parts[j] for j in limiting),
        tilts=len(tilts),
        slack_m=0.5 * lever * float(tilts[1] - tilts[0]),
    )


class JawApproach:
    """The gripper's approach to grasp locations: tool-and-wrist spheres, TCP and cone.

    Args:
        field: the mold's distance field (mold frame).
        gripper: the gripper (default :class:`Gripper`).
        down_rad, cone_rad: the approach's tilt below horizontal and its cone half-angle.
        clearance_m: what a location's best cone orientation must keep from the mold.
    """

    def __init__(
        self,
        field: DistanceField,
        gripper: Gripper | None = None,
        down_rad: float = APPROACH_DOWN_RAD,
        cone_rad: float = CONE_RAD,
        clearance_m: float = JAW_CLEARANCE_M,
    ) -> None:
        self.field = field
        self.gripper = gripper or Gripper()
        self.down_rad, self.cone_rad, self.clearance_m = down_rad, cone_rad, clearance_m
        self.T_flange_tcp = grasp_tcp(self.gripper)
        tool = self.gripper.spheres()
        self.spheres = with_wrist(tool, Iiwa14(payload=self.gripper.payload))
        n_tool = len(tool.radii)
        # A sphere holding every sphere of tool and wrist (flange frame), for quick keep-out tests.
        c = self.spheres.centers_flange
        self._bound_centre = 0.5 * (c.min(axis=0) + c.max(axis=0))
        self._bound_radius = float(
            (np.linalg.norm(c - self._bound_centre, axis=1) + self.spheres.radii).max()
        )
        self.parts = tuple(
            ("gripper body" if j < 2 else "finger of the open jaw") if j < n_tool else "wrist"
            for j in range(len(self.spheres.radii))
        )

    def frames(self, positions, edge_dirs, out_dirs) -> np.ndarray:
        """:func:`approach_frames` with this approach's tilt."""
        return approach_frames(positions, edge_dirs, out_dirs, self.down_rad)

    def clearance(self, positions, edge_dirs, out_dirs) -> ConeClearance:
        """:func:`cone_clearance` of the locations (n, 3) over this approach's cone."""
        T = self.frames(positions, edge_dirs, out_dirs)
        return cone_clearance(
            T, self.T_flange_tcp, self.cone_rad, self.field, self.spheres, self.parts
        )

    def reachable(
        self,
        positions,
        edge_dirs,
        out_dirs,
        n_tilts: int = 21,
        keepout: ArmKeepout | None = None,
        stage: int | None = None,
    ) -> np.ndarray:
        """Per location (n,), whether a cone orientation keeps the clearance: a strict test.

        It checks ``n_tilts`` orientations evenly over the cone (21: every 2.5 deg) and asks
        one of them to clear the mold, without the slack between them that
        :meth:`ConeClearance.impossible` grants. With ``n_tilts - 1`` dividing 100 the
        orientations are among the 101 the placement checks, so every location accepted here
        passes the placement's test too. With a ``keepout`` the same orientation must also
        keep its clearance from the arms placed before, as they are during ``stage``.
        """
        T = self.frames(positions, edge_dirs, out_dirs)
        if keepout is None:
            cc = cone_clearance(
                T, self.T_flange_tcp, self.cone_rad, self.field, self.spheres, self.parts, n_tilts
            )
            return cc.best_m >= self.clearance_m
        return self.clear_tilt(positions, edge_dirs, out_dirs, keepout, stage, n_tilts, True)[0]

    def clear_tilt(
        self,
        positions,
        edge_dirs,
        out_dirs,
        keepout: ArmKeepout,
        stage: int,
        n_tilts: int = 21,
        any_tilt: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per location (n,): whether a cone tilt clears both the mold and ``keepout``, and which.

        Of the ``n_tilts`` orientations whose tool and wrist keep this approach's clearance from
        the mold and the keep-out's from the arms in ``stage``, the one with the largest margin
        to the nearer of the two (rad; 0 where none clears). ``any_tilt`` stops at the first
        that clears, trying them in order of their clearance from the mold: the same answer to
        whether one does, a fraction of the keep-out queries.
        """
        if stage is None:
            raise ValueError("a reachability test against a keep-out needs the stage")
        T = self.frames(positions, edge_dirs, out_dirs)
        tilts = np.linspace(-self.cone_rad, self.cone_rad, max(2, n_tilts))
        T_f = flange_poses(T, self.T_flange_tcp[None], tilts).reshape(len(T), -1, 4, 4)
        c = np.matmul(T_f[..., :3, :3], self.spheres.centers_flange.T).swapaxes(-1, -2)
        c = c + T_f[..., None, :3, 3]  # (n, t, s, 3)
        d = np.asarray(self.field.distance(c.reshape(-1, 3)), dtype=float).reshape(c.shape[:3])
        margin = (d - self.spheres.radii).min(axis=2) - self.clearance_m  # (n, t)
        ok = margin >= 0.0
        n, n_s = c.shape[0], c.shape[2]
        # Tilts in order of their clearance from the mold, a few at a time: with ``any_tilt``
        # a location is decided by the first that also clears the arms (most often the first).
        order = np.argsort(-margin, axis=1, kind="stable")
        margin = np.where(ok, margin, -np.inf)
        undecided = ok.any(axis=1)
        tested = np.zeros_like(ok)
        for lo in range(0, margin.shape[1], 3):
            cols = order[:, lo : lo + 3]
            rows = np.repeat(np.arange(n), cols.shape[1]).reshape(n, -1)
            todo = ok[rows, cols] & undecided[:, None]
            if not todo.any():
                break
            r, t = rows[todo], cols[todo]
            pts = c[r, t].reshape(-1, 3)
            gap = keepout.clearance(pts, np.tile(self.spheres.radii, len(r)), stage)
            gap = gap.reshape(len(r), n_s).min(axis=1) - keepout.clearance_m
            margin[r, t] = np.minimum(margin[r, t], gap)
            tested[r, t] = True
            if any_tilt:
                undecided[r[gap >= 0.0]] = False
        margin[~tested] = -np.inf  # tilts never tested against the arms (any_tilt) do not count
        k = margin.argmax(axis=1)
        best = margin[np.arange(n), k] >= 0.0
        return best, np.where(best, tilts[k], 0.0)


class ArmKeepout:
    """The arms placed before the grasping robots, as spheres stage by stage (mold frame).

    During a drape stage the draping arm rolls that stage's paths while the grasping robots
    hold the ply; a gripper held there must keep ``clearance_m`` from every sphere of every
    configuration the arm takes in the stage. The grasp planner asks it of the orientation
    that also clears the mold, the placement of the grasping robots of every configuration
    (``plans.placement.cell.ArmCollision``, the same clearance).

    Args:
        centres: sphere centres of each configuration (n, m, 3), mold frame (m).
        radii: their radii (m,) (m).
        stages: the first and last drape stage each configuration is used in (n, 2).
        clearance_m: what a sphere must keep from them (m).
    """

    def __init__(
        self, centres: np.ndarray, radii: np.ndarray, stages: np.ndarray, clearance_m: float
    ) -> None:
        self.centres = np.asarray(centres, dtype=float).reshape(len(stages), -1, 3)
        self.radii = np.asarray(radii, dtype=float).reshape(-1)
        self.stages = np.asarray(stages, dtype=int).reshape(-1, 2)
        if self.centres.shape[1] != len(self.radii):
            raise ValueError(
                f"{self.centres.shape[1]} sphere centres per configuration, {len(self.radii)} radii"
            )
        self.clearance_m = float(clearance_m)
        self._cells: dict[int, tuple | None] = {}

    def _stage_cells(self, stage: int):
        """The spheres of the configurations used in ``stage``, bucketed into cells."""
        if stage not in self._cells:
            used = (self.stages[:, 0] <= stage) & (self.stages[:, 1] >= stage)
            if used.any():
                c = np.ascontiguousarray(self.centres[used].reshape(-1, 3))
                r = np.tile(self.radii, int(used.sum()))
                # Cells half the reach of a query: fewer spheres looked at than larger ones.
                cell = 0.5 * (float(self.radii.max()) + self.clearance_m)
                self._cells[stage] = (c, r, cell, *build_cells(c, cell))
            else:
                self._cells[stage] = None
        return self._cells[stage]

    def clearance(
        self, points: np.ndarray, radii: np.ndarray, stage: int, exact: bool = False
    ) -> np.ndarray:
        """Smallest gap (k,) of spheres ``(points (k, 3), radii (k,))`` to the arms in ``stage``.

        Below ``clearance_m`` exactly where the gap is: a gap at least the clearance is
        reported as at least that (possibly inf; always inf where no arm is used in the
        stage), a smaller one as an upper bound of it, below the clearance. ``exact`` gives
        the exact gap wherever it is below the clearance.
        """
        pts = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 3))
        r = np.ascontiguousarray(np.broadcast_to(np.asarray(radii, dtype=float), (len(pts),)))
        out = np.full(len(pts), np.inf)
        got = self._stage_cells(stage)
        if got is None or not len(pts):
            return out
        c, rad, cell, origin, dims, start, items = got
        # A sphere of the arms can be nearer than the clearance only with its centre this far
        # beyond the query sphere's surface.
        reach = float(rad.max()) + self.clearance_m
        stop = -np.inf if exact else self.clearance_m
        sphere_gaps(pts, r, c, rad, origin, cell, dims, start, items, reach, stop, out)
        return out

    def clear(self, points: np.ndarray, radii: np.ndarray, stage: int) -> np.ndarray:
        """Whether each sphere (k,) keeps the clearance from the arms in ``stage``."""
        return self.clearance(points, radii, stage) >= self.clearance_m
