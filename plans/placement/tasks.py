"""What a robot must do, in the mold frame: drape strokes for the roller, grasp locations.

Turns a drape result (and optionally a grasp plan file) into waypoint poses, TCPs and tolerance
cones for placement. Placement-independent work (TCP assignment, tool-mold collision of the
cone orientations) happens once here; nothing here knows where a robot stands.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from plans.errors import LayupError
from plans.grasp.approach import (
    APPROACH_DOWN_RAD,
    CONE_RAD,
    ArmKeepout,
    ConeClearance,
    JawApproach,
    cone_clearance,
)
from plans.robot.model import Iiwa14
from plans.robot.se3 import rot_y, rot_z
from plans.robot.spheres import DistanceField, with_wrist
from plans.robot.tcp_assignment import assign_tcps, flange_poses
from plans.robot.tools import Gripper, Roller

if TYPE_CHECKING:
    from plans.drape.result import DrapeResult


ROBOT_NAMES = ("drape", "grasp1", "grasp2")
_R_HALF_TURN_Z = rot_z(np.pi)


def placement_roller() -> Roller:
    """The roller as placement models it.

    Its contact spheres sit 4 mm (not 2) inside the roller surface: the mold's 5 mm distance
    field puts a few tenths of a millimetre of interpolation error on curved parts, which would
    otherwise count a roller pressing a fillet as a collision.
    """
    return Roller(contact_allowance_m=0.004)


@dataclass(frozen=True)
class Task:
    """Waypoint paths one robot must follow or reach, with what layer 1 screens them by.

    Attributes:
        name: ``drape``, ``grasp1`` or ``grasp2``.
        T_mold_waypoints: waypoint frames per path, each (n_k, 4, 4), in the mold frame.
        T_flange_tcp: the TCP of each waypoint per path, each (n_k, 4, 4) (TCP assignment).
        cone_rad: the 1-axis tolerance (Eq. 8): TCP y fixed, TCP z within this of the
            waypoint z.
        T_mold_flange_options: per waypoint of all paths concatenated, the flange poses within
            the tolerance cone over the TCP candidates that do not collide with the mold,
            (N, m, 4, 4); ``options_valid`` (N, m) marks the usable ones.
        options_valid: see above.
        speed_mps: process speed along the paths (m/s), or None for point targets.
        force_n: force the TCP presses with along its z axis (N).
        path_stage: the drape stage of each path (grasp tasks: 0, one group of points).
        waypoint_stages: the first and last stage during which each waypoint of all paths
            concatenated is used, (N, 2) (a drape waypoint: its path's stage twice).
        alternatives: optionally, other waypoint frames and TCPs per path that do the same
            job (the roller turned half a turn about the pressing direction); layer 2 tries
            them for a path that fails.
        continuous: whether each path is one continuous motion (drape strokes) or a set of
            separate point targets (grasp locations).
        tcp_candidates: optionally, every TCP the tool offers, (k, 4, 4), with the cone tilts
            ``cone_tilts`` (t,), the tool-and-wrist spheres and clearance the assignment used:
            what layer 2 needs to assign the TCPs of a path again for a given placement.
        T_mold_flange_any: optionally, per waypoint, flange poses over a spread of all TCP
            candidates (both frame variants) and the cone's edges and centre, (N, m', 4, 4),
            with ``any_valid`` (N, m'): what that re-assignment may reach, for layer 1.
        cone_clearance: optionally (grasp tasks), the best clearance of tool and wrist to
            the mold over each waypoint's whole approach cone (:func:`cone_clearance`).
    """

    name: str
    T_mold_waypoints: tuple[np.ndarray, ...]
    T_flange_tcp: tuple[np.ndarray, ...]
    cone_rad: float
    T_mold_flange_options: np.ndarray
    options_valid: np.ndarray
    speed_mps: float | None
    force_n: float
    path_stage: tuple[int, ...]
    continuous: bool
    waypoint_stages: np.ndarray
    alternatives: tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]] | None = None
    tcp_candidates: np.ndarray | None = None
    cone_tilts: np.ndarray | None = None
    tool_spheres: object | None = None
    clearance_m: float = 0.0
    T_mold_flange_any: np.ndarray | None = None
    any_valid: np.ndarray | None = None
    cone_clearance: ConeClearance | None = None

    def __post_init__(self) -> None:
        if len(self.T_mold_waypoints) != len(self.T_flange_tcp) or not self.T_mold_waypoints:
            raise LayupError(f"task {self.name}: needs at least one path and a TCP per waypoint")
        n = self.n_waypoints
        if self.T_mold_flange_options.shape[0] != n or self.options_valid.shape[0] != n:
            raise LayupError(f"task {self.name}: layer-1 options must cover every waypoint")
        if not 0.0 <= self.cone_rad < np.pi / 2:
            raise LayupError(f"task {self.name}: cone_rad must lie in [0, pi/2)")

    @property
    def n_waypoints(self) -> int:
        """Waypoints over all paths."""
        return int(sum(len(T) for T in self.T_mold_waypoints))

    @property
    def positions(self) -> np.ndarray:
        """All waypoint positions (N, 3) in the mold frame."""
        return np.concatenate([T[:, :3, 3] for T in self.T_mold_waypoints])

    def path_offsets(self) -> np.ndarray:
        """Start index of each path in the concatenated waypoints, plus the total, (k + 1,)."""
        return np.concatenate([[0], np.cumsum([len(T) for T in self.T_mold_waypoints])])


def cone_options(
    T_mold_wp: np.ndarray,
    T_flange_tcps: np.ndarray,
    tilts_rad: np.ndarray,
    field: DistanceField | None,
    tool_spheres,
    clearance_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Flange poses (n, k * t, 4, 4) over TCP candidates and cone tilts, and their validity.

    ``T_flange_tcps`` is either the candidates every waypoint may use, (k, 4, 4), or one TCP
    per waypoint, (n, 1, 4, 4) (k = 1). A pose is invalid when a tool sphere comes closer than
    the clearance to the mold (contact spheres: closer than 0), as layer 1 of Sec. 7.7.1
    discards colliding cone orientations.
    """
    n, t = len(T_mold_wp), len(tilts_rad)
    if T_flange_tcps.ndim == 4:
        k = 1
        T_f = np.concatenate(
            [flange_poses(T_mold_wp[i : i + 1], T_flange_tcps[i], tilts_rad) for i in range(n)]
        ).reshape(n, t, 4, 4)
    else:
        k = len(T_flange_tcps)
        T_f = flange_poses(T_mold_wp, T_flange_tcps, tilts_rad).reshape(n, k * t, 4, 4)
    valid = np.ones((n, k * t), dtype=bool)
    if field is not None:
        c = np.einsum("nmij,sj->nmsi", T_f[..., :3, :3], tool_spheres.centers_flange)
        c = c + T_f[..., None, :3, 3]
        d = np.asarray(field.distance(c.reshape(-1, 3)), dtype=float).reshape(c.shape[:3])
        need = np.where(tool_spheres.contact, 0.0, clearance_m)
        valid = ~np.any(d - tool_spheres.radii < need, axis=2)
    return T_f, valid


def drape_task(
    paths,
    field: DistanceField,
    roller: Roller | None = None,
    speed_mps: float = 0.03,
    force_n: float = 20.0,
    cone_rad: float = np.deg2rad(10.0),
    tcp_step_rad: float = np.deg2rad(10.0),
    n_tilts: int = 5,
    clearance_m: float = 0.005,
) -> Task:
    """The draping robot's task: every drape path, with a TCP per waypoint (Sec. 7.6).

    Args:
        paths: drape paths (``DrapePath``: positions (n, 3), rotations (n, 3, 3), stage).
        field: the mold's distance field (mold frame).
        roller: the roller (default :func:`placement_roller`).
        speed_mps: roller speed along the paths (m/s).
        force_n: drape force (N).
        cone_rad: 1-axis tolerance of the roller (rad).
        tcp_step_rad: spacing of the TCP candidates on the contact circle (rad).
        n_tilts: tilts across the cone of each waypoint's assigned TCP for layer 1 (odd
            keeps the centre).
        clearance_m: clearance of the fork spheres to the mold (m).

    Returns:
        The task.
    """
    roller = roller or placement_roller()
    if not paths:
        raise LayupError("the drape result has no drape paths to place a robot for")
    _, T_c = roller.tcp_candidates(tcp_step_rad)
    # The wrist goes with the flange pose: a TCP or cone orientation that puts link 7 or 6
    # into the mold fails wherever the robot stands, so it is screened out here with the tool.
    spheres = with_wrist(roller.spheres(), Iiwa14(payload=roller.payload))
    tilts = np.linspace(-cone_rad, cone_rad, max(1, n_tilts)) if n_tilts > 1 else np.zeros(1)
    wps, tcps, opts, valid, stages, wps_alt, tcps_alt = [], [], [], [], [], [], []
    any_opts, any_valid = [], []
    # Every other candidate at the cone's edges and centre: the spread a re-assignment of
    # TCPs for a placement (layer 2's last retry) chooses from, screened for layer 1.
    T_spread = T_c[::2]
    tilts_spread = np.array([-cone_rad, 0.0, cone_rad])
    for p in paths:
        # Drape path frames are the roller's TCP targets: z into the mold (pressing).
        T = np.tile(np.eye(4), (len(p.positions), 1, 1))
        T[:, :3, :3] = p.rotations
        T[:, :3, 3] = p.positions
        # The roller is symmetric about its mid-plane, so a stroke can also be rolled with the
        # fork turned half a turn about the pressing direction (axle y reversed): another
        # arm configuration for the same stroke.
        T_alt = T.copy()
        T_alt[:, :3, :3] = T[:, :3, :3] @ _R_HALF_TURN_Z
        o, v = [], []
        ao, av = [], []
        for Tw, wl, tl in ((T, wps, tcps), (T_alt, wps_alt, tcps_alt)):
            a = assign_tcps(Tw, T_c, field=field, tool_spheres=spheres, clearance_m=clearance_m)
            wl.append(Tw)
            tl.append(a.T_flange_tcp)
            # Layer 1 screens the orientations layer 2 will try: the assigned TCP turned
            # across its tolerance cone (Fig. 30), not TCPs layer 2 never uses.
            oo, vv = cone_options(Tw, a.T_flange_tcp[:, None], tilts, field, spheres, clearance_m)
            o.append(oo)
            v.append(vv)
            oo, vv = cone_options(Tw, T_spread, tilts_spread, field, spheres, clearance_m)
            ao.append(oo)
            av.append(vv)
        any_opts.append(np.concatenate(ao, axis=1))
        any_valid.append(np.concatenate(av, axis=1))
        opts.append(np.concatenate(o, axis=1))
        valid.append(np.concatenate(v, axis=1))
        stages.append(int(p.stage))
    _check_pressing_direction(wps, field)
    return Task(
        name="drape",
        T_mold_waypoints=tuple(wps),
        T_flange_tcp=tuple(tcps),
        cone_rad=float(cone_rad),
        T_mold_flange_options=np.concatenate(opts),
        options_valid=np.concatenate(valid),
        speed_mps=float(speed_mps),
        force_n=float(force_n),
        path_stage=tuple(stages),
        continuous=True,
        alternatives=(tuple(wps_alt), tuple(tcps_alt)),
        tcp_candidates=T_c,
        cone_tilts=tilts,
        tool_spheres=spheres,
        clearance_m=float(clearance_m),
        T_mold_flange_any=np.concatenate(any_opts),
        any_valid=np.concatenate(any_valid),
        waypoint_stages=np.concatenate(
            [np.full((len(T), 2), s, dtype=int) for T, s in zip(wps, stages, strict=True)]
        ),
    )


def _check_pressing_direction(T_wps: list[np.ndarray], field: DistanceField) -> None:
    """Raise if waypoint z axes point out of the mold: a flipped frame makes every IK fail."""
    T = np.concatenate(T_wps)
    p, z = T[:, :3, 3], T[:, :3, 2]
    d_in = np.asarray(field.distance(p + 0.01 * z))
    d_out = np.asarray(field.distance(p - 0.01 * z))
    if np.mean(d_in < d_out) < 0.5:
        raise LayupError(
            "drape path frames must have z pointing into the mold (the roller's pressing "
            "direction); these point out of it"
        )


@dataclass(frozen=True)
class GraspLocation:
    """A place a gripper must reach: position, edge direction and outward direction.

    Attributes:
        position: the location in the mold frame (3,) (m).
        edge_dir: unit direction of the ply edge at the grasp point (3,).
        out_dir: unit horizontal direction out of the ply, perpendicular to the edge (3,).
        stages: first and last stage during which it may be held beside the draping arm.
        grasp_point: index of the expert grasp point it holds (-1 if unknown).
    """

    position: np.ndarray
    edge_dir: np.ndarray
    out_dir: np.ndarray
    stages: tuple[int, int] = (1, 1)
    grasp_point: int = -1


def _edge_frame(nodes: np.ndarray, gp) -> tuple[np.ndarray, np.ndarray]:
    """Edge direction and horizontal outward direction of a grasp point on the draped net."""
    (ra, ca), (rb, cb) = gp.nodes
    ex = nodes[rb, cb] - nodes[ra, ca]
    ex = ex / np.linalg.norm(ex)
    inner = {
        "y_min": (ra + 1, ca),
        "y_max": (ra - 1, ca),
        "x_min": (ra, ca + 1),
        "x_max": (ra, ca - 1),
    }[gp.edge]
    out = nodes[ra, ca] - nodes[inner]
    out = np.array([out[0], out[1], 0.0])
    exh = np.array([ex[0], ex[1], 0.0])
    if np.linalg.norm(exh) > 1e-9:
        exh /= np.linalg.norm(exh)
        out -= (out @ exh) * exh
    if np.linalg.norm(out) < 1e-9:
        out = np.cross([0.0, 0.0, 1.0], exh if np.linalg.norm(exh) > 1e-9 else [1.0, 0.0, 0.0])
    return ex, out / np.linalg.norm(out)


def grasp_locations(
    result: DrapeResult,
    robot: int,
    grasp_plan: str | Path | dict | None = None,
    heights_m: tuple[float, ...] = (0.05, 0.12, 0.20),
    outward_m: tuple[float, ...] = (0.0, 0.08),
) -> list[GraspLocation]:
    """The locations grasping robot ``robot`` (0: grasp1, 1: grasp2) must reach.

    With a grasp plan (``grasp.json`` or its parsed dict) they are the plan's locations; without
    one, every draped grasp point of the robot lifted over the height band the grasp planner
    searches (up to 200 mm; from 50 mm, as lower down the open jaw itself reaches into the
    mold) and moved out from the ply edge as the planner may (``outward_m``), so the robot
    reaches wherever the planner may choose.
    """
    nodes = result.drape.nodes
    gps = result.expert.grasp_points
    out: list[GraspLocation] = []
    if grasp_plan is not None:
        plan = grasp_plan
        if not isinstance(plan, dict):
            try:
                plan = json.loads(Path(grasp_plan).read_text())
            except (OSError, ValueError) as exc:
                raise LayupError(f"cannot read grasp plan '{grasp_plan}': {exc}") from None
        try:
            stages = plan["robots_plan"][robot]["stages"]
            for s in stages:
                if s.get("location_m", ()) is None:
                    continue  # the robot has let go of the ply by this stage
                gp = gps[int(s["grasp_point"])]
                ex, ey = _edge_frame(nodes, gp)
                p = np.asarray(s["location_m"], dtype=float).reshape(3)
                st = int(s.get("stage", 1))
                out.append(GraspLocation(p, ex, ey, (st, st), int(s["grasp_point"])))
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise LayupError(
                f"grasp plan has no usable robots_plan[{robot}].stages[k].location_m: {exc!r}"
            ) from None
    else:
        for gp in gps:
            if gp.robot != robot:
                continue
            ex, ey = _edge_frame(nodes, gp)
            # The gripper lets go as the roller reaches the point in its last stage, so it
            # holds the point beside the draping arm through the stage before.
            last = max(1, int(gp.last_stage) - 1)
            for h in heights_m:
                for o in outward_m:
                    p = np.asarray(gp.position, dtype=float) + np.array([0.0, 0.0, h]) + o * ey
                    out.append(GraspLocation(p, ex, ey, (1, last), gps.index(gp)))
    if not out:
        raise LayupError(f"no grasp locations for {ROBOT_NAMES[robot + 1]}")
    return out


#: The cone a grasp location keeps about its tilt clear of the arms placed before (rad).
KEEPOUT_CONE_RAD = float(np.deg2rad(1.0))


def _keepout_clear(opts, spheres, keepout: ArmKeepout, locations) -> np.ndarray:
    """Per option (n, m): whether its tool and wrist keep clear of ``keepout`` in its stages."""
    n, m = opts.shape[:2]
    c = np.matmul(opts[..., :3, :3], spheres.centers_flange.T).swapaxes(-1, -2)
    c = c + opts[..., None, :3, 3]  # (n, m, s, 3)
    ok = np.ones((n, m), dtype=bool)
    for i, loc in enumerate(locations):
        for stage in range(int(loc.stages[0]), int(loc.stages[1]) + 1):
            clear = keepout.clear(c[i].reshape(-1, 3), np.tile(spheres.radii, m), stage)
            ok[i] &= clear.reshape(m, -1).all(axis=1)
    return ok


def grasp_task(
    locations: list[GraspLocation],
    name: str,
    field: DistanceField,
    gripper: Gripper | None = None,
    approach_down_rad: float = APPROACH_DOWN_RAD,
    cone_rad: float = CONE_RAD,
    n_tilts: int = 5,
    clearance_m: float = 0.01,
    neighbourhood_m: float = 0.05,
    keepout: ArmKeepout | None = None,
) -> Task:
    """A grasping robot's task: every grasp location, each reached on its own (Sec. 7.8.2).

    The approach cone of a location: the gripper's jaw along the ply edge, its approach axis
    pointing into the ply, tilted down by ``approach_down_rad`` from horizontal, free to turn
    about the edge by ``cone_rad``. Kept low (15 +- 25 deg), the grasping arm stays out beside
    the mold, below the draping arm, rather than reaching over the part from above. Layer 1
    screens the cone's orientations against the capability map over the neighbourhood N of each
    location (the location and the 26 points ``neighbourhood_m`` around it, one map voxel, where
    impedance control may move the gripper); layer 2 solves IK at the locations themselves, with
    the cone as tolerance. With a ``keepout`` (the draping arm, placed first) an orientation
    whose tool and wrist come closer to it than its clearance in the location's stages is
    invalid too, so layer 1 and the TCP assignment aim the IK at one clear of both.
    """
    jaw = JawApproach(field, gripper, approach_down_rad, cone_rad)
    T_tcp, spheres = jaw.T_flange_tcp, jaw.spheres
    where = (
        [loc.position for loc in locations],
        [loc.edge_dir for loc in locations],
        [loc.out_dir for loc in locations],
    )
    T_wp = jaw.frames(*where)
    reach = jaw.clearance(*where)
    if keepout is not None:
        # The tilt clear of both mold and arms is the one to hold: aim each location there and
        # keep the IK within a degree of it (the finger moves a few millimetres at most),
        # where the whole cone would let it settle on a tilt in the other arm's way.
        for i, loc in enumerate(locations):
            tilt = 0.0
            for stage in range(int(loc.stages[0]), int(loc.stages[1]) + 1):
                ok, t = jaw.clear_tilt(*(np.asarray(w[i])[None] for w in where), keepout, stage)
                if ok[0]:
                    tilt = float(t[0])
                    break
            T_wp[i, :3, :3] = T_wp[i, :3, :3] @ rot_y(tilt)
        cone_rad = KEEPOUT_CONE_RAD
    tilts = np.linspace(-cone_rad, cone_rad, n_tilts) if n_tilts > 1 else np.zeros(1)
    opts, valid = cone_options(T_wp, T_tcp[None], tilts, field, spheres, clearance_m)
    if neighbourhood_m > 0.0:
        g = neighbourhood_m * np.array([-1.0, 0.0, 1.0])
        shifts = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T  # (27, 3)
        # Centre first, so that the options layer 1 samples include the location itself.
        shifts = shifts[np.argsort(np.linalg.norm(shifts, axis=1), kind="stable")]
        T_n = np.repeat(T_wp[:, None], len(shifts), axis=1).copy()
        T_n[:, :, :3, 3] += shifts[None]
        o, v = cone_options(T_n.reshape(-1, 4, 4), T_tcp[None], tilts, field, spheres, clearance_m)
        m = len(shifts) * len(tilts)
        opts = o.reshape(len(T_wp), len(shifts), len(tilts), 4, 4).reshape(len(T_wp), m, 4, 4)
        valid = v.reshape(len(T_wp), m)
    if keepout is not None:
        valid = valid & _keepout_clear(opts, spheres, keepout, locations)
    return Task(
        name=name,
        T_mold_waypoints=(T_wp,),
        T_flange_tcp=(np.repeat(T_tcp[None], len(T_wp), axis=0),),
        cone_rad=float(cone_rad),
        T_mold_flange_options=opts,
        options_valid=valid,
        speed_mps=None,
        force_n=0.0,
        path_stage=(0,),
        continuous=False,
        waypoint_stages=np.array([loc.stages for loc in locations], dtype=int).reshape(-1, 2),
        cone_clearance=reach,
    )


__all__ = [
    "ROBOT_NAMES",
    "ConeClearance",
    "GraspLocation",
    "Task",
    "cone_clearance",
    "cone_options",
    "drape_task",
    "grasp_locations",
    "grasp_task",
]
