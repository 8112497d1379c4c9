"""``layup bench sim``: the emulated cell's real-time factor and where its time goes.

Three arms at 1 kHz, impedance rolling, the ply, camera at 5 Hz at its configured intrinsics.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cell.commands.sim import (
    DEFAULT_CONFIG,
    DRAPE_FORCE_N,
    ROLL_SPEED_MPS,
    STIFFNESS_N_M,
    cosine_move,
    path_trajectory,
    roll_plan,
)
from cell.config import build_cell, load_config
from cell.hal import ImpedanceCommand


def bench(
    seconds: float = 4.0, camera_hz: float = 5.0, seed: int = 0, worker: bool = True
) -> dict:
    """Run the benchmark; return its figures.

    Args:
        seconds: Emulated time to run, s.
        camera_hz: Camera frame rate, Hz.
        seed: Emulator seed.
        worker: Render in a child process while the physics steps on (else in the loop).
    """
    from drivers.pybullet.worlds import world_for_config
    from sim.world import WorldOptions

    config = load_config(DEFAULT_CONFIG)
    world = world_for_config(
        config, WorldOptions(seed=seed, render_worker=worker, camera_hz=camera_hz)
    )
    devices = build_cell(config, world=world)
    try:
        for d in devices.values():
            d.configure()
            d.activate()
        drape = next(devices[s.name] for s in config.of_kind("robot") if s.role == "draping")
        camera = next(d for d in devices.values() if d.kind == "camera")
        q_above, Q, P = roll_plan(world, drape)
        q0 = drape.joint_state().positions_rad
        drape.execute(cosine_move(q0, q_above, 2.0))
        drape.set_impedance(ImpedanceCommand(STIFFNESS_N_M, DRAPE_FORCE_N))
        drape.execute(cosine_move(drape.joint_state().positions_rad, Q[0], 1.0))
        world.run(0.3)
        forces: list[float] = []
        period = int(round(1.0 / (camera_hz * world.dt_s)))
        frames = 0
        render0, ply0 = world.render_time_s, world.ply_time_s
        wall0, sim0 = time.perf_counter(), world.time_s
        arm = world.arms[drape.name]
        forward = True
        while world.time_s - sim0 < seconds:
            Qs, Ps = (Q, P) if forward else (Q[::-1], P[::-1])
            traj = path_trajectory(drape.joint_state().positions_rad, Qs, Ps, ROLL_SPEED_MPS)
            from sim.trajectory import sample_hermite

            q_ref, qd_ref = sample_hermite(traj.times_s, traj.positions_rad,
                                           traj.velocities_rad_s, world.dt_s)  # fmt: skip
            arm.follow(q_ref, qd_ref)
            # Step in camera periods so that the camera captures at its rate during the motion.
            while arm.busy and world.time_s - sim0 < seconds:
                world.step(period)
                camera.capture()
                frames += 1
                forces.append(world.roller_force_n(drape.name))
            forward = not forward
        wall = time.perf_counter() - wall0
        sim_t = world.time_s - sim0
        render = world.render_time_s - render0
        ply = world.ply_time_s - ply0
        return {
            "realtime_factor": sim_t / wall,
            "sim_time_s": sim_t,
            "wall_time_s": wall,
            "arms": len(world.arms),
            "physics_hz": 1.0 / world.dt_s,
            "camera_hz": camera_hz,
            "frames": frames,
            "render_worker": worker,
            "render_ms_per_frame": 1e3 * render / max(frames, 1),
            "ply_share": ply / wall,
            "render_share": render / wall,
            "physics_and_control_share": (wall - render - ply) / wall,
            "realtime_factor_without_camera": sim_t / max(wall - render, 1e-9),
            "mean_roller_force_n": float(np.mean(forces)) if forces else 0.0,
        }
    finally:
        for d in devices.values():
            d.close()
        world.close()


def run(args: argparse.Namespace) -> int:
    """Handle ``layup bench sim``: rendering in the loop (the baseline) and in a worker."""
    import os

    if not (0 < args.seconds <= 600):
        from plans.errors import LayupError

        raise LayupError(f"--seconds must be in (0, 600], got {args.seconds}")
    inloop = bench(args.seconds, worker=False)
    worker = bench(args.seconds, worker=True)
    out = {k: round(v, 4) if isinstance(v, float) else v for k, v in inloop.items()}
    out.pop("render_worker")
    out["realtime_factor_render_worker"] = round(worker["realtime_factor"], 4)
    out["render_worker_speedup"] = round(worker["realtime_factor"] / inloop["realtime_factor"], 3)
    out["target_realtime_factor"] = 20.0
    # The machine's load says how far these figures are from an idle machine's.
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    out["cpus"] = os.cpu_count()
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title="bench sim: emulated cell speed")
        table.add_column("quantity")
        table.add_column("value", justify="right")
        for k, v in out.items():
            table.add_row(k, f"{v}")
        Console().print(table)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``layup bench sim``."""
    p = sub.add_parser(
        "sim",
        help="real-time factor of the emulated cell",
        description="Run the emulated cell (three arms at 1 kHz, impedance rolling, ply, camera "
        "at 5 Hz) twice, rendering in the physics loop and in a worker process, and report how "
        "much faster than real time it runs.",
    )
    p.add_argument("--seconds", type=float, default=4.0, help="emulated seconds (default 4)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)
