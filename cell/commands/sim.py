"""``layup sim``: a self-test of the emulator and its HAL fakes, not an execution.

Rolls at 20 N, grasps, lifts, releases by air jet, heats, captures, through the HAL fakes on
the PyBullet emulator. It reads the emulator's own state to script and measure that (the ply's
true nodes, the physics' roller force), which execution never may: running a plan on a cell
is ``layup run``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cell.config import CellConfig, build_cell, load_config
from cell.hal import GripState, ImpedanceCommand, JointTrajectory, Robot
from plans.errors import InfeasibleError, LayupError
from plans.robot.ik import ConstrainedIk, IkSettings, IkTarget
from plans.robot.model import Iiwa14
from plans.robot.se3 import rot_x

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim.yaml"
DRAPE_FORCE_N = 20.0
STIFFNESS_N_M = (3000.0, 3000.0, 2000.0)
ROLL_SPEED_MPS = 0.03
#: Height of the fingertips above the mold when taking a ply corner lying on it, m.
FINGER_CLEARANCE_M = 0.015
#: Heater set-point of the self-test, degC (the paper's air temperature).
HEATER_SETPOINT_C = 45.0
#: Approach of a stroke: this far back from its first waypoint along the pressing axis, m.
APPROACH_M = 0.04
#: Height over the ply corner the gripper comes down from, m.
ABOVE_CORNER_M = 0.06
#: Air pulse that blows the ply off the opened fingers, s.
AIR_PULSE_S = 0.2
#: Strokes at least this share of the longest one count as long (tried first).
LONG_STROKE_SHARE = 0.8
#: Half a turn about x: turns a frame whose z leaves the surface into one whose z enters it.
R_FLIP = rot_x(np.pi)[:3, :3]


@dataclass
class SmokeResult:
    """What the smoke scenario measured."""

    realtime_factor: float
    sim_time_s: float
    wall_time_s: float
    mean_roller_force_n: float
    force_std_n: float
    force_samples: int
    tacked_nodes: int
    grasped_nodes: int
    lift_m: float
    released_nodes: int
    heater_c: float
    points: int


# -- motion helpers ------------------------------------------------------------------------


def move_time(dq: np.ndarray, vmax: np.ndarray, share: float = 0.4) -> float:
    """Duration of a cosine-profile move of ``dq`` peaking at ``share`` of ``vmax``, s."""
    return max(0.5, float(np.max(np.pi / 2 * np.abs(dq) / (share * vmax))))


def cosine_move(q0: np.ndarray, q1: np.ndarray, duration_s: float, n: int = 25) -> JointTrajectory:
    """A rest-to-rest joint move with a cosine speed profile."""
    t = np.linspace(0.0, duration_s, n)
    s = (1 - np.cos(np.pi * t / duration_s)) / 2
    sd = np.pi / (2 * duration_s) * np.sin(np.pi * t / duration_s)
    dq = q1 - q0
    return JointTrajectory(t, q0 + np.outer(s, dq), np.outer(sd, dq))


def path_trajectory(q_now: np.ndarray, Q: np.ndarray, P: np.ndarray, speed: float):
    """A trajectory from ``q_now`` through configurations ``Q`` at TCP speed ``speed``."""
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    t = np.concatenate([[0.0], 0.3 + np.concatenate([[0.0], np.cumsum(seg / speed)])])
    q = np.vstack([q_now, Q])
    qd = np.zeros_like(q)
    qd[2:-1] = (q[3:] - q[1:-2]) / (t[3:] - t[1:-2])[:, None]
    return JointTrajectory(t, q, qd)


class Planner:
    """IK of plans.robot for one robot and tool, in world coordinates."""

    def __init__(self, T_world_robot: np.ndarray, tool, force_n: float = 0.0) -> None:
        self.T_world_robot = np.asarray(T_world_robot)
        self.T_robot_world = np.linalg.inv(self.T_world_robot)
        self.tool = tool
        self.ik = ConstrainedIk(
            Iiwa14(payload=tool.payload), IkSettings(contact_force_n=force_n, max_restarts=10),
            seed=0,
        )  # fmt: skip

    def solve(self, T_world_tcp: np.ndarray, q_guess: np.ndarray) -> np.ndarray:
        """Joint positions putting the tool's TCP at ``T_world_tcp``, or raise InfeasibleError."""
        res = self.ik.solve(IkTarget(self.T_robot_world @ T_world_tcp, self.tool.T_flange_tcp),
                            q_guess)  # fmt: skip
        if not res.success:
            raise InfeasibleError(
                f"target at {np.round(T_world_tcp[:3, 3], 3).tolist()} m is out of reach of the "
                f"robot at {np.round(self.T_world_robot[:3, 3], 3).tolist()} m ({res.failed})"
            )
        return res.q


def _pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def _execute(robot: Robot, traj: JointTrajectory) -> None:
    robot.execute(traj)


def _move_to(robot: Robot, q1: np.ndarray) -> None:
    q0 = robot.commanded_position()
    _execute(robot, cosine_move(q0, q1, move_time(q1 - q0, robot.limits.max_speed_rad_s)))


# -- the scenario ----------------------------------------------------------------------------


def run_smoke(config: CellConfig, mold: str = "D", seconds: float = 3.0, seed: int = 0):
    """Run the smoke scenario; returns a :class:`SmokeResult`."""
    from drivers.pybullet.worlds import world_for_config
    from sim.world import WorldOptions

    # The ply settles in a child process while the physics steps on (same ply, faster loop).
    world = world_for_config(config, WorldOptions(mold=mold, seed=seed, ply_worker=True))
    devices = build_cell(config, world=world)
    roles = {s.name: s.role for s in config.of_kind("robot")}
    drape_name = next(n for n, r in roles.items() if r == "draping")
    grip_spec = config.of_kind("gripper")[0]
    try:
        for d in devices.values():
            d.configure()
            d.activate()
        wall0, sim0 = time.perf_counter(), world.time_s
        heater = next(d for d in devices.values() if d.kind == "heater")
        heater.set_setpoint(HEATER_SETPOINT_C)
        heater.enable()
        forces, tacked0 = _roll(world, devices[drape_name], seconds)
        grasped, lift, released = _grasp_corner(world, devices[grip_spec.mounted_on],
                                                devices[grip_spec.name])  # fmt: skip
        world.run_until(
            lambda: abs(heater.temperature_c() - HEATER_SETPOINT_C) < 0.1, timeout_s=20.0
        )
        camera = next(d for d in devices.values() if d.kind == "camera")
        frame = camera.capture()
        wall = time.perf_counter() - wall0
        sim_t = world.time_s - sim0
        return SmokeResult(
            realtime_factor=sim_t / wall,
            sim_time_s=sim_t,
            wall_time_s=wall,
            mean_roller_force_n=float(np.mean(forces)),
            force_std_n=float(np.std(forces)),
            force_samples=len(forces),
            tacked_nodes=int(world.ply.tacked.sum() - tacked0) if world.ply else 0,
            grasped_nodes=grasped,
            lift_m=lift,
            released_nodes=released,
            heater_c=heater.temperature_c(),
            points=len(frame.points_camera),
        )
    finally:
        for d in devices.values():
            d.close()
        world.close()


def candidate_paths(world, T_world_robot: np.ndarray) -> list:
    """Drape strokes, long ones first and nearest the robot first among equals in length."""
    paths = world.drape.paths
    lengths = np.array([p.length_m for p in paths])
    T = world.T_world_mold_nominal
    base = T_world_robot[:3, 3]
    dist = np.array([np.linalg.norm((T[:3, :3] @ p.positions.mean(0) + T[:3, 3] - base)[:2])
                     for p in paths])  # fmt: skip
    long = lengths >= LONG_STROKE_SHARE * lengths.max()
    order = sorted(range(len(paths)), key=lambda i: (not long[i], dist[i]))
    return [paths[i] for i in order]


def _pressing_frames(world, path, R_world: np.ndarray) -> np.ndarray:
    """Stroke frames with z into the mold (the roller TCP's pressing axis), checked, not assumed.

    The roller presses along its TCP z; a waypoint frame whose z leaves the surface (outward
    normal) is turned half a turn about its x axis so that the roller still presses into it.
    """
    n_mold = world.mold.normal(path.positions[:, :2])
    n_world = n_mold @ world.T_world_mold_nominal[:3, :3].T
    out = np.einsum("ni,ni->n", R_world[:, :, 2], n_world) > 0
    R = R_world.copy()
    R[out] = R_world[out] @ R_FLIP
    return R


def roll_plan(world, robot: Robot):
    """IK of the approach and stroke configurations for the draping robot.

    Tries the strokes of :func:`candidate_paths` in turn and takes the first one the robot
    reaches at its placement.

    Raises:
        InfeasibleError: No stroke is reachable from the robot's placement.
    """
    arm = world.arms[robot.name]
    roller = arm.tool.roller
    planner = Planner(arm.T_world_robot, roller, DRAPE_FORCE_N)
    T_wm = world.T_world_mold_nominal
    q = robot.joint_state().positions_rad
    last: InfeasibleError | None = None
    for path in candidate_paths(world, arm.T_world_robot)[:12]:
        P = path.positions @ T_wm[:3, :3].T + T_wm[:3, 3]
        R = np.einsum("ij,njk->nik", T_wm[:3, :3], path.rotations)
        R = _pressing_frames(world, path, R)
        try:
            q_above = planner.solve(_pose(R[0], P[0] - APPROACH_M * R[0][:, 2]), q)
            Q, guess = [], q_above
            for i in range(len(P)):
                guess = planner.solve(_pose(R[i], P[i]), guess)
                Q.append(guess)
        except InfeasibleError as exc:
            last = exc
            continue
        return q_above, np.array(Q), P
    raise InfeasibleError(
        f"no drape stroke of mold '{world.mold.name}' is reachable by {robot.name!r} at its "
        f"placement: {last}; move the robot (T_world_robot) closer"
    )


def _roll(world, robot: Robot, seconds: float):
    q_above, Q, P = roll_plan(world, robot)
    _move_to(robot, q_above)
    robot.set_impedance(ImpedanceCommand(STIFFNESS_N_M, DRAPE_FORCE_N))
    # Move the spring's equilibrium down onto the surface: the contact force builds up.
    q = robot.commanded_position()
    _execute(robot, cosine_move(q, Q[0], 1.0))
    world.run(0.3)
    tacked0 = int(world.ply.tacked.sum()) if world.ply else 0
    forces: list[float] = []
    probe = _ForceProbe(world, robot.name, forces)
    world.add_controller(probe)
    end = world.time_s + seconds
    forward = True
    while world.time_s < end:
        Qs, Ps = (Q, P) if forward else (Q[::-1], P[::-1])
        _execute(robot, path_trajectory(robot.commanded_position(), Qs, Ps, ROLL_SPEED_MPS))
        forward = not forward
    probe.active = False
    q = robot.commanded_position()
    _execute(robot, cosine_move(q, q_above, 1.0))
    robot.set_impedance(None)
    if not forces:
        raise LayupError("the roller never touched the mold")
    return np.array(forces), tacked0


class _ForceProbe:
    """Samples the roller-mold contact force (from the physics) every 10 physics steps."""

    def __init__(self, world, arm: str, out: list[float]) -> None:
        self.world, self.arm, self.out, self.active, self.k = world, arm, out, True, 0

    def __call__(self) -> None:
        self.k += 1
        if self.active and self.k % 10 == 0:
            self.out.append(self.world.roller_force_n(self.arm))


def _over_mold(world, p_mold: np.ndarray) -> bool:
    lo, hi = world.mold.mesh_arrays()[0].min(axis=0), world.mold.mesh_arrays()[0].max(axis=0)
    return bool(np.all(p_mold[:2] >= lo[:2]) and np.all(p_mold[:2] <= hi[:2]))


def _grasp_corner(world, robot: Robot, gripper) -> tuple[int, float, int]:
    arm = world.arms[robot.name]
    tool = arm.tool.gripper
    planner = Planner(arm.T_world_robot, tool)
    ply = world.ply
    T_wm = world.T_world_mold
    pw = ply.positions_world(T_wm).reshape(*ply.shape, 3)
    rows, cols = ply.shape
    corners = [(0, 0), (0, cols - 1), (rows - 1, 0), (rows - 1, cols - 1)]
    corners = [rc for rc in corners if not ply.tacked[rc]] or corners
    base = arm.T_world_robot[:3, 3]
    corner = min(corners, key=lambda rc: np.linalg.norm(pw[rc][:2] - base[:2]))
    target = pw[corner]
    # Fingers point down, closing across the edge.
    R_down = rot_x(np.pi)[:3, :3]
    q = robot.joint_state().positions_rad
    q_above = planner.solve(_pose(R_down, target + [0, 0, ABOVE_CORNER_M]), q)
    _move_to(robot, q_above)
    # The ply settles on while the arm approaches: aim at where the corner is now.
    target = ply.positions_world(world.T_world_mold).reshape(*ply.shape, 3)[corner].copy()
    # Fingertips stop short of the mold where the corner lies on it (the fingers' reach takes
    # the ply from there); the arm would otherwise push the fingers into the mold.
    T_mw = np.linalg.inv(world.T_world_mold)
    p_mold = T_mw[:3, :3] @ target + T_mw[:3, 3]
    surface = float(world.mold.height(p_mold[None, :2])[0]) if _over_mold(world, p_mold) else -1.0
    target[2] = max(target[2], world.T_world_mold[2, 3] + surface + FINGER_CLEARANCE_M)
    q_at = planner.solve(_pose(R_down, target), robot.joint_state().positions_rad)
    _move_to(robot, q_at)
    state = gripper.close_fingers()
    grasped = len(ply.held_nodes(gripper.name)) if state is GripState.HOLDING else 0
    nodes = ply.held_nodes(gripper.name)
    z0 = ply.positions[nodes[:, 0], nodes[:, 1], 2].mean() if grasped else 0.0
    _move_to(robot, q_above)
    world.run(0.2)
    lift = float(ply.positions[nodes[:, 0], nodes[:, 1], 2].mean() - z0) if grasped else 0.0
    gripper.open_fingers()
    before = len(ply.held_nodes(gripper.name))
    gripper.air_pulse(AIR_PULSE_S)
    released = before - len(ply.held_nodes(gripper.name))
    return grasped, lift, released


# -- CLI ---------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    """Handle ``layup sim``."""
    from plans.mold import builtin_names

    if args.mold not in builtin_names():
        names = ", ".join(builtin_names())
        raise LayupError(f"unknown mold {args.mold!r}; built-in molds: {names}")
    if not (0 < args.seconds <= 600):
        raise LayupError(f"--seconds must be in (0, 600], got {args.seconds}")
    config = load_config(args.config)
    res = run_smoke(config, args.mold, args.seconds, args.seed)
    out = {k: round(v, 4) if isinstance(v, float) else v for k, v in vars(res).items()}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"layup sim: mold {args.mold}, {args.seconds:g} s rolling")
        table.add_column("quantity")
        table.add_column("value", justify="right")
        for k, v in out.items():
            table.add_row(k, f"{v}")
        Console().print(table)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``layup sim``."""
    p = sub.add_parser(
        "sim",
        help="self-test of the emulator and its HAL fakes (not an execution: see layup run)",
        description="A self-test of the emulator: roll a drape path at 20 N under impedance "
        "control, grasp a ply corner, lift and release it with the air jet, heat to 45 C and take "
        "a camera frame, all through the HAL fakes on the PyBullet emulator, scripted and "
        "measured from the emulator's own state; print what was measured. Running a plan on a "
        "cell is 'layup run'.",
    )
    p.add_argument("--mold", default="D", metavar="NAME", help="built-in mold (default D)")
    p.add_argument("--seconds", type=float, default=3.0, metavar="S",
                   help="emulated time spent rolling (default 3)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, metavar="N", help="emulator seed (default 0)")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), metavar="CONFIG.yaml",
                   help="cell configuration (default configs/sim.yaml)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)
