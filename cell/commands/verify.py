"""``layup verify``: check a plan bundle as a runner would, and every sample of its motion.

Reads the bundle (schema, files, arrays, the hashes against its job and mold) and checks
the knots' interpolation at 1 kHz: joint range, speed, acceleration, jerk, the roller on the
surface while rolling, and no arm-arm or tool-mold contact. Exit 2 with one line if the
bundle cannot be run or a check fails (after the table, or ``--json``).
"""

from __future__ import annotations

import argparse
import json

from cell.bench.motion import ACC_TOL, JERK_TOL, SPEED_TOL

#: How far past a joint limit a sample may read, rad: the rounding of a TOPP-RA spline through
#: waypoints on a limit (a few nrad), far below what the HAL allows a controller (2e-4 rad).
RANGE_TOL_RAD = 1e-6


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``verify`` subcommand."""
    p = sub.add_parser("verify", help="check a plan bundle and every 1 kHz sample of it")
    p.add_argument("bundle", metavar="DIR", help="a folder written by 'layup plan'")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def failures(rep: dict, limits_tol=(SPEED_TOL, ACC_TOL, JERK_TOL)) -> list[str]:
    """What a check report says fails, one phrase each (empty: every target holds)."""
    out = []
    for name, r in rep["robots"].items():
        if r["range_margin_rad"] < -RANGE_TOL_RAD:
            out.append(f"{name} leaves its joint range by {-r['range_margin_rad']:.2e} rad")
        for key, tol, what in (("speed_ratio", limits_tol[0], "speed"),
                               ("acc_ratio", limits_tol[1], "acceleration"),
                               ("jerk_ratio", limits_tol[2], "jerk")):  # fmt: skip
            if r[key] > tol:
                out.append(f"{name} joint {what} {r[key]:.3f} of its limit")
        if r["mold_clearance_m"] < 0.0:
            out.append(f"{name} touches the mold outside rolling ({r['mold_clearance_m']:.4f} m)")
    roll = rep["rolling"]
    if roll["axle_error_m"] > 1e-3:
        out.append(f"roller axle {roll['axle_error_m'] * 1e3:.2f} mm off one radius")
    if roll["max_depth_m"] > 1e-3:
        out.append(f"roller {roll['max_depth_m'] * 1e3:.2f} mm deep in the mold")
    if roll["speed_ratio"] > limits_tol[0]:
        out.append(f"roller speed {roll['speed_ratio']:.3f} of the cap")
    if roll["waypoint_miss_m"] > 2e-3:
        out.append(f"a drape waypoint {roll['waypoint_miss_m'] * 1e3:.1f} mm from the roller")
    if rep["arm_clearance_m"] <= 0.0:
        at = rep["arm_clearance_at"]
        out.append(f"arms {' and '.join(at['arms'])} touch at {at['t_s']:.2f} s")
    return out


def run(args: argparse.Namespace) -> int:
    """Load the bundle (or every ply's of a laminate) and check it."""
    from plans.motion.bundle import is_laminate, load_bundle, load_laminate

    if not is_laminate(args.bundle):
        return _verify(load_bundle(args.bundle), args.bundle, args.json)
    lam = load_laminate(args.bundle)
    reports = []
    for p, b in zip(lam.manifest["plies"], lam.plies, strict=True):
        if not args.json:
            print(f"ply {p['index'] + 1} ({p['bundle']}):")
        reports.append(_verify(b, b.folder, args.json, quiet_json=True))
    if args.json:
        print(json.dumps({"plies": reports}))
    else:
        print(f"verified: every target holds on all {len(reports)} plies")
    return 0


def _verify(b, name, as_json: bool, quiet_json: bool = False):
    """Check one ply's bundle; print its table (or JSON); raise if a check fails."""
    from plans.drape.result import drape_job
    from plans.motion.bundle import BundleError, bundle_job
    from plans.motion.verify import check_plan
    from plans.placement.tasks import placement_roller
    from plans.robot.tools import Gripper

    man = b.manifest
    _, job = bundle_job(man)

    mold, result = drape_job(job)
    tools = {"drape": placement_roller(), "grasp1": Gripper(), "grasp2": Gripper()}
    rep = check_plan(b.knots, man["schedule"], {r: b.T_mold_robot(r) for r in b.knots}, tools,
                     b.limits, man["process"]["roller_speed_mps"], mold, result.paths)  # fmt: skip
    bad = failures(rep)
    if as_json and quiet_json:
        if bad:
            raise BundleError(f"'{name}' fails its checks: " + "; ".join(bad))
        return rep | {"failures": bad}
    if as_json:
        print(json.dumps(rep | {"failures": bad}))
    else:
        for robot, r in rep["robots"].items():
            print(f"{robot}: speed {r['speed_ratio']:.3f}, acceleration {r['acc_ratio']:.3f}, "
                  f"jerk {r['jerk_ratio']:.3f} of the limits; mold clearance "
                  f"{r['mold_clearance_m'] * 1e3:.1f} mm")  # fmt: skip
        roll = rep["rolling"]
        print(f"rolling: axle {roll['axle_error_m'] * 1e3:.2f} mm off one radius, "
              f"{roll['max_depth_m'] * 1e3:.2f} mm deep at most, speed "
              f"{roll['speed_ratio']:.3f} of the cap, waypoints within "
              f"{roll['waypoint_miss_m'] * 1e3:.2f} mm; arm-arm clearance "
              f"{rep['arm_clearance_m'] * 1e3:.1f} mm")  # fmt: skip
    if bad:
        raise BundleError(f"'{name}' fails its checks: " + "; ".join(bad))
    if not as_json and not quiet_json:
        print("verified: every target holds")
    return 0
