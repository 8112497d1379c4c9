"""``layup register``: the setup phase: find where the mold stands, re-plan for it.

The camera, then the draping robot's touches, measure the mold's pose through the HAL
(:mod:`cell.registration`); the bundle is then re-planned for it
(:func:`plans.motion.replan.replan_bundle`) into a new bundle that ``layup run`` executes.
On the emulator, ``--offset`` moves the emulated mold first (the mold misplacement fault),
and the camera and the touches see it where it then stands.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from pathlib import Path

import numpy as np

from plans.errors import LayupError

#: A measured displacement below both of these leaves the plan as it is: it is within what the
#: touches resolve, and far inside what the roller's impedance absorbs.
REPLAN_ABOVE_M = 1e-4
REPLAN_ABOVE_RAD = math.radians(0.01)
#: What ``layup register`` writes beside the bundle it leaves.
REGISTRATION_FILE = "registration.json"


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``layup register``."""
    p = sub.add_parser(
        "register",
        help="measure where the mold stands (camera, then touch) and re-plan for it",
        description="Register the mold of PLAN_DIR on the cell of CONFIG: the depth camera's "
        "cloud is matched to the mold (FPFH, RANSAC, ICP), then the draping robot touches it "
        "and a rigid fit of the touches gives its pose; the bundle is re-planned for that "
        "pose into --out (default PLAN_DIR/registered). Prints the mold's displacement from "
        "the plan's nominal pose.",
    )
    p.add_argument("config", metavar="CONFIG.yaml", help="cell configuration")
    p.add_argument("plan", metavar="PLAN_DIR", help="plan bundle folder ('layup plan')")
    p.add_argument("--offset", metavar="DX_MM,DY_MM,DYAW_DEG",
                   help="emulator only: move the emulated mold by this first (a first "
                   "negative value needs '=': --offset=-10,6,-1.5)")  # fmt: skip
    p.add_argument("--out", metavar="DIR", help="registered bundle (default PLAN_DIR/registered)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def parse_offset(text: str) -> tuple[float, float, float]:
    """``(dx_m, dy_m, dyaw_rad)`` from ``"DX_MM,DY_MM,DYAW_DEG"``, or a one-line error."""
    parts = [s.strip() for s in str(text).split(",")]
    try:
        if len(parts) != 3:
            raise ValueError
        dx, dy, dyaw = (float(v) for v in parts)
    except ValueError:
        raise LayupError(f"--offset {text!r}: give three numbers DX_MM,DY_MM,DYAW_DEG, "
                         "e.g. --offset 12,-5,1.5") from None  # fmt: skip
    if not all(math.isfinite(v) for v in (dx, dy, dyaw)):
        raise LayupError(f"--offset {text!r}: the numbers must be finite")
    return dx * 1e-3, dy * 1e-3, math.radians(dyaw)


def bundle_mold(bundle):
    """The mold a bundle was planned for (its hash was checked when the bundle was loaded)."""
    from plans.job import builtin_job, load_job
    from plans.mold import builtin

    src = str(bundle.manifest["job"].get("source", ""))
    mold = bundle.manifest["mold"]
    if str(mold.get("source", "")).startswith("builtin:"):
        return builtin(mold["name"])
    job = builtin_job(src.split(":", 1)[1]) if src.startswith("builtin:") else load_job(src)
    return job.mold.load()


def bundle_roller(bundle):
    """The draping roller a bundle was planned with."""
    from plans.robot.tools import Roller

    r = bundle.manifest["roller"]
    T = np.asarray(r["T_flange_axle"], float)
    return Roller(diameter_m=2.0 * float(r["radius_m"]), width_m=float(r["width_m"]),
                  axle_offset_m=float(T[2, 3]))  # fmt: skip


def needs_replan(T_nominal_measured: np.ndarray) -> bool:
    """Whether a measured displacement is large enough to re-plan for."""
    D = np.asarray(T_nominal_measured, float)
    angle = math.acos(float(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return bool(np.linalg.norm(D[:3, 3]) > REPLAN_ABOVE_M or angle > REPLAN_ABOVE_RAD)


def register_and_replan(cell, bundle, out: Path, seed: int = 0, log=None) -> dict:
    """Register the mold on ``cell`` (active devices) and write the bundle to run into ``out``.

    ``out`` gets the re-planned bundle, or, when the displacement is below
    :data:`REPLAN_ABOVE_M` and :data:`REPLAN_ABOVE_RAD`, a copy of ``bundle`` (the plan
    stands), and :data:`REGISTRATION_FILE` either way. Returns what ``layup register``
    prints.

    Raises:
        RegistrationError: the registration refused (one line).
        InfeasibleError: the mold moved where a robot no longer verifies; nothing written.
    """
    from cell.registration.register import register_mold
    from plans.motion.replan import replan_bundle

    say = log or (lambda msg: None)
    t0 = time.perf_counter()
    mold = bundle_mold(bundle)
    say("registering the mold: camera, then touch")
    reg = register_mold(cell.camera, cell.robots["drape"], cell.clock, mold,
                        bundle_roller(bundle), cell.T_world_robot["drape"], np.eye(4),
                        bundle.limits, seed=seed)  # fmt: skip
    result = reg.to_json()
    D = reg.T_nominal_measured
    out = Path(out)
    replanned = needs_replan(D)
    if replanned:
        say("re-planning the bundle for the measured pose")
        report = replan_bundle(bundle.folder, D, out, log=say)
        result["replan"] = report.summary()
    else:
        _copy_bundle(Path(bundle.folder), out, D)
    result["replanned"] = replanned
    result["bundle"] = str(out)
    result["time_s"] = round(time.perf_counter() - t0, 3)
    (out / REGISTRATION_FILE).write_text(json.dumps(result, indent=1) + "\n")
    return result


def _copy_bundle(src: Path, out: Path, measured: np.ndarray) -> None:
    """``src`` into ``out`` as it is, its manifest noting the registration it stands for."""
    from cell.commands._common import staged_output

    if out.resolve() == src.resolve():
        raise LayupError("--out must differ from PLAN_DIR when the plan stands as it is")
    with staged_output(out) as tmp:
        for f in src.iterdir():
            if f.is_file():
                shutil.copy2(f, tmp / f.name)
        man = json.loads((tmp / "plan.json").read_text())
        man["registration"] = {
            "T_nominal_measured": np.eye(4).tolist(),
            "measured": np.round(measured, 9).tolist(),
            "replanned": False,
            "source_bundle": str(src.resolve()),
        }
        (tmp / "plan.json").write_text(json.dumps(man, indent=1))


def run(args: argparse.Namespace) -> int:
    """Handle ``layup register``."""
    import sys

    from cell.commands.runner import emulated_cell
    from cell.config import load_config
    from plans.motion.bundle import load_bundle

    offset = parse_offset(args.offset) if args.offset is not None else None
    config = load_config(args.config)
    bundle = load_bundle(args.plan)
    out = Path(args.out) if args.out else Path(args.plan) / "registered"
    emu, cell = emulated_cell(config, bundle, args.seed, offset=offset, ply=False)
    try:
        say = (lambda m: None) if args.json else (lambda m: print(f"layup register: {m}",
                                                                    file=sys.stderr))  # fmt: skip
        result = register_and_replan(cell, bundle, out, args.seed, say)
    finally:
        emu.close()
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        _table(result)
    return 0


def _table(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="layup register: the mold's displacement from the plan")
    t.add_column("")
    for k in ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"):
        t.add_column(k, justify="right")
    for row in ("camera_only", "estimated"):
        t.add_row(row, *(f"{result[row][k]:.3f}" for k in result[row]))
    Console().print(t)
    print(f"camera fitness {result['fitness']:.3f}, rmse {result['rmse_mm']:.2f} mm; "
          f"{result['touch_points']} touches, rmse {result['touch_rmse_mm']:.3f} mm; "
          f"{'re-planned' if result['replanned'] else 'plan stands'} -> {result['bundle']} "
          f"({result['time_s']:.1f} s)")  # fmt: skip
