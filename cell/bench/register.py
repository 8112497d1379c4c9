"""``layup bench register``: how well and how fast the setup phase finds the mold.

Per built-in mold, seeded trials on the emulated cell: the mold misplaced uniformly within
+-50 mm (x, y) and +-10 deg (yaw), the camera with its D415-like noise and dropouts; the
camera's estimate alone (the baseline, the paper's reason for touching) beside camera plus
touch, as errors against the true pose, and the time per registration. Then trials where the
camera sees nothing useful (every pixel dropped, the mold off the table region), which must
be refused. Last, registration plus re-plan of a plan bundle of mold D, end to end, as
``layup register`` does it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from plans.errors import LayupError

#: Targets of the registration issue.
TOUCH_MAX_MM = 1.0
TOUCH_MAX_DEG = 0.1
SHARE_MIN = 0.95
REPLAN_WALL_MAX_S = 20.0
OFFSET_MM = 50.0
YAW_DEG = 10.0
CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim.yaml"


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench register``."""
    p = sub.add_parser("register", help="registration error and time over seeded offsets")
    p.add_argument("--trials", type=int, default=100, metavar="N",
                   help="offset trials per mold (default 100)")  # fmt: skip
    p.add_argument("--blind", type=int, default=4, metavar="N",
                   help="trials per mold and kind where the camera sees nothing (default 4)")
    p.add_argument("--molds", default=None, help="comma-separated built-in molds (default all)")
    p.add_argument("--plan", metavar="PLAN_DIR",
                   help="bundle of mold D for the register + re-plan timing (default: plan "
                   "the built-in D job into out/bench-plans/D)")  # fmt: skip
    p.add_argument("--replans", type=int, default=3, metavar="N",
                   help="register + re-plan trials on the D bundle (default 3; 0 skips)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed (default 0)")
    p.add_argument("--workers", type=int, default=2, metavar="N", help="processes (default 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_bench)


def _errors(T_true: np.ndarray, T_est: np.ndarray) -> tuple[float, float]:
    """Position error (mm, at the mold origin) and rotation error (deg) of an estimate."""
    E = np.linalg.inv(T_true) @ T_est
    angle = math.degrees(math.acos(float(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))
    return float(np.linalg.norm(E[:3, 3]) * 1e3), angle


class _Cell:
    """An emulated cell without a ply, its robots where the configuration puts them.

    With no plan to take a home pose from, the draping robot starts upright over its base
    (from its folded park pose the way to a tall mold's probes, F's, runs through the mold).
    """

    def __init__(self, mold: str, seed: int) -> None:
        from cell.config import build_cell, load_config
        from cell.execution.cell import Cell
        from drivers.pybullet.clock import SimClock
        from drivers.pybullet.worlds import world_for_config
        from sim.world import WorldOptions

        config = load_config(CONFIG)
        drape = config.plan_roles["drape"]
        self.world = world_for_config(config, WorldOptions(mold=mold, ply=False, seed=seed),
                                      q0={drape: np.zeros(7)})  # fmt: skip
        self.devices = build_cell(config, world=self.world)
        self.cell = Cell.from_config(config, self.devices, SimClock(self.world))
        self.cell.bring_up()

    def close(self) -> None:
        for d in self.devices.values():
            d.close()
        self.world.close()


def mold_trials(mold: str, trials: int, blind: int, seed: int) -> dict:
    """All trials of one mold: offsets, then blind ones; errors, refusals and times."""
    from cell.registration.register import register_mold
    from plans.mold import builtin
    from plans.motion.limits import MotionLimits
    from plans.placement.tasks import placement_roller
    from sim import faults as flt

    emu = _Cell(mold, seed)
    m = builtin(mold)
    roller = placement_roller()
    limits = MotionLimits.iiwa14()
    cell = emu.cell
    rng = np.random.default_rng([seed, sum(map(ord, mold))])
    rows, refusals = [], []

    robot = cell.robots["drape"]
    arm = emu.world.arms[robot.name]
    q_home = np.array(robot.commanded_position())

    def attempt(k: int):
        try:
            return register_mold(cell.camera, robot, cell.clock, m, roller,
                                 cell.T_world_robot["drape"], np.eye(4), limits, seed=k)
        except LayupError:
            # A refusal may leave the arm anywhere (a blocked probe): the next trial starts
            # from home, in position control, as a person would put it back.
            with contextlib.suppress(LayupError):
                robot.wait()
            with contextlib.suppress(LayupError):
                robot.set_impedance(None)
            with emu.world.lock:
                arm.reset(q_home)
                arm.hold()
            raise

    try:
        for k in range(trials):
            dx, dy = rng.uniform(-OFFSET_MM, OFFSET_MM, 2) * 1e-3
            dyaw = math.radians(rng.uniform(-YAW_DEG, YAW_DEG))
            T_true = flt.MoldMisplacement(dx, dy, 0.0, dyaw).offset()
            emu.world.set_mold_pose(T_true)
            t = time.perf_counter()
            try:
                reg = attempt(k)
            except LayupError as exc:
                refusals.append({"trial": k, "why": str(exc)})
                continue
            cam = _errors(T_true, reg.camera.T_world_mold)
            fin = _errors(T_true, reg.T_world_mold)
            rows.append({"trial": k, "camera_mm": cam[0], "camera_deg": cam[1],
                         "touch_mm": fin[0], "touch_deg": fin[1],
                         "time_s": time.perf_counter() - t})  # fmt: skip
        blind_rows = []
        for kind in ("empty_frames", "failed_frames", "off_table"):
            for k in range(blind):
                T_true = np.eye(4)
                if kind == "off_table":
                    # Off the table region the camera looks at: 0.25-0.4 m from its place.
                    r, a = rng.uniform(0.25, 0.4), rng.uniform(0, 2 * math.pi)
                    T_true = flt.MoldMisplacement(r * math.cos(a), r * math.sin(a)).offset()
                emu.world.set_mold_pose(T_true)
                dropout = kind.endswith("_frames")
                if dropout:
                    mode = "empty" if kind == "empty_frames" else "fail"
                    emu.world.inject(flt.CameraDropout(cell.camera.name, 5.0, mode))
                    cell.clock.sleep(0.01)
                try:
                    reg = attempt(trials + k)
                    err = _errors(T_true, reg.T_world_mold)
                    wrong = err[0] > TOUCH_MAX_MM or err[1] > TOUCH_MAX_DEG
                    blind_rows.append({"kind": kind, "refused": False, "wrong": wrong})
                except LayupError as exc:
                    blind_rows.append({"kind": kind, "refused": True, "wrong": False,
                                       "why": str(exc)})  # fmt: skip
                if dropout:
                    cell.clock.sleep(5.0)  # the dropout ends
    finally:
        emu.close()
    return {"mold": mold, "rows": rows, "refusals": refusals, "blind": blind_rows}


def _summary(res: dict, trials: int) -> dict:
    rows = res["rows"]
    out = {"mold": res["mold"], "trials": trials, "answered": len(rows),
           "refused": len(res["refusals"])}  # fmt: skip
    if rows:
        a = {k: np.array([r[k] for r in rows]) for k in rows[0]}
        ok = (a["touch_mm"] <= TOUCH_MAX_MM) & (a["touch_deg"] <= TOUCH_MAX_DEG)
        out |= {
            "camera_p50_mm": round(float(np.median(a["camera_mm"])), 3),
            "camera_p95_mm": round(float(np.percentile(a["camera_mm"], 95)), 3),
            "camera_p95_deg": round(float(np.percentile(a["camera_deg"], 95)), 4),
            "touch_p50_mm": round(float(np.median(a["touch_mm"])), 4),
            "touch_p95_mm": round(float(np.percentile(a["touch_mm"], 95)), 4),
            "touch_max_mm": round(float(a["touch_mm"].max()), 4),
            "touch_p95_deg": round(float(np.percentile(a["touch_deg"], 95)), 5),
            "time_p50_s": round(float(np.median(a["time_s"])), 2),
        }
        # Refused trials count against the share: an answer is what the target asks for.
        out["within_1mm_0.1deg"] = round(float(ok.sum()) / trials, 3)
    else:
        out["within_1mm_0.1deg"] = 0.0
    blind = res["blind"]
    out["blind_refused"] = f"{sum(b['refused'] for b in blind)}/{len(blind)}"
    out["false_accepts"] = sum(b["wrong"] for b in blind)
    out["targets_met"] = bool(out["within_1mm_0.1deg"] >= SHARE_MIN and out["false_accepts"] == 0)
    out["refusal_reasons"] = sorted({r["why"].split(":")[0] for r in res["refusals"]})
    return out


def replan_trials(plan: Path, n: int, seed: int) -> dict:
    """Register + re-plan of ``plan`` on the emulator, ``n`` seeded offsets: wall times."""
    import shutil
    import tempfile

    from cell.commands.register import register_and_replan
    from cell.commands.runner import emulated_cell
    from cell.config import load_config
    from plans.motion.bundle import load_bundle

    config = load_config(CONFIG)
    bundle = load_bundle(plan)
    rng = np.random.default_rng([seed, 18])
    rows = []
    for k in range(n):
        dx, dy = rng.uniform(-10.0, 10.0, 2) * 1e-3
        dyaw = math.radians(rng.uniform(-2.0, 2.0))
        emu, cell = emulated_cell(config, bundle, seed, offset=(dx, dy, dyaw), ply=False)
        out = Path(tempfile.mkdtemp(prefix="layup-bench-replan-"))
        try:
            t = time.perf_counter()
            try:
                res = register_and_replan(cell, bundle, out / "registered", seed=k)
                wall = time.perf_counter() - t
                rows.append({"offset": [round(dx * 1e3, 1), round(dy * 1e3, 1),
                                        round(math.degrees(dyaw), 2)],
                             "wall_s": round(wall, 2), "replanned": res["replanned"],
                             "registration_s": res["times_s"],
                             "replan_s": (res.get("replan") or {}).get("times_s", {})
                             .get("total")})  # fmt: skip
            except LayupError as exc:
                rows.append({"offset": [round(dx * 1e3, 1), round(dy * 1e3, 1),
                                        round(math.degrees(dyaw), 2)], "error": str(exc)})
        finally:
            emu.close()
            shutil.rmtree(out, ignore_errors=True)
    walls = [r["wall_s"] for r in rows if "wall_s" in r]
    return {"bundle": str(plan), "trials": rows,
            "max_wall_s": max(walls) if walls else None,
            "targets_met": bool(walls and len(walls) == n and max(walls) < REPLAN_WALL_MAX_S)}


def run_bench(args: argparse.Namespace) -> int:
    """Handle ``layup bench register``."""
    from plans.mold import builtin_names

    if args.trials < 1 or args.blind < 0 or args.replans < 0 or args.workers < 1:
        raise LayupError("--trials must be >= 1, --blind and --replans >= 0, --workers >= 1")
    names = builtin_names()
    molds = [m.strip() for m in (args.molds or ",".join(names)).split(",") if m.strip()]
    bad = [m for m in molds if m not in names]
    if bad:
        raise LayupError(f"unknown mold {bad[0]!r}; built-in molds: {', '.join(names)}")
    t0 = time.perf_counter()
    partial = Path("out/bench-register")
    partial.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(mold_trials, m, args.trials, args.blind, args.seed) for m in molds]
        results = []
        for f in futures:
            results.append(f.result())
            # Each mold's trials as they come: a long bench cut short keeps what it measured.
            name = results[-1]["mold"]
            (partial / f"{name}.json").write_text(json.dumps(results[-1]) + "\n")
    rows = [_summary(r, args.trials) for r in results]
    replan = None
    if args.replans:
        if args.plan:
            plan = Path(args.plan)
        else:
            from cell.bench.run import plan_for

            plan = plan_for("D", Path("out/bench-plans"))
        replan = replan_trials(plan, args.replans, args.seed)
    report = {"rows": rows, "replan": replan, "wall_s": round(time.perf_counter() - t0, 1),
              "trials": [r for r in results]}  # fmt: skip
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    _print(rows, replan)
    return 0


def _print(rows: list[dict], replan: dict | None) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="layup bench register: error of the mold's pose (camera only is the "
              "baseline); p95 over answered trials, 'ok' over all")  # fmt: skip
    cols = {"mold": "mold", "trials": "trials", "refused": "refused",
            "camera_p95_mm": "camera\nmm", "camera_p95_deg": "camera\ndeg",
            "touch_p95_mm": "+touch\nmm", "touch_max_mm": "+touch\nmax mm",
            "touch_p95_deg": "+touch\ndeg", "within_1mm_0.1deg": "ok\n<=1mm,0.1deg",
            "blind_refused": "blind\nrefused", "false_accepts": "false\naccepts",
            "time_p50_s": "time\ns", "targets_met": "targets\nmet"}  # fmt: skip
    for c in cols.values():
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(*(str(r.get(c, "-")) for c in cols))
    con = Console(width=max(120, Console().width), highlight=False)
    con.print(t)
    for r in rows:
        if r["refusal_reasons"]:
            con.print(f"{r['mold']}: refused because: {'; '.join(r['refusal_reasons'])}")
    if replan is not None:
        for tr in replan["trials"]:
            con.print(f"register + re-plan {replan['bundle']}, offset {tr['offset']}: "
                      + (f"{tr['wall_s']} s" if "wall_s" in tr else f"refused: {tr['error']}"),
                      markup=False)
        con.print(f"register + re-plan: max {replan['max_wall_s']} s (target < "
                  f"{REPLAN_WALL_MAX_S:g} s): {'met' if replan['targets_met'] else 'NOT met'}")
