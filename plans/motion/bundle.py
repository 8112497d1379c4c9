"""The plan bundle: one folder that execution runs without re-planning (``plan.json`` + NPZ).

Writes the manifest and the trajectories of a planned cell, and reads them back with every
check a runner needs first: the schema, the files, the arrays' shapes, and the hashes that
tie the bundle to its job file and mold geometry.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from plans.errors import LayupError
from plans.motion.knots import timeline_knots
from plans.motion.limits import MotionLimits
from plans.motion.schedule import ROBOTS, MotionPlan
from plans.robot.tools import Gripper, Roller

if TYPE_CHECKING:
    from plans.mold import Mold


#: The manifest's schema; a bundle of another schema is refused.
SCHEMA = 1
#: A laminate's bundle: this manifest in the folder, one single-ply bundle per ply beside it.
LAMINATE_MANIFEST = "laminate.json"
LAMINATE_SCHEMA = 1
ACTIONS = ("roll", "transit", "regrasp", "reposition", "hold", "release", "wait", "grasp")


class BundleError(LayupError):
    """A plan bundle cannot be run as it is: missing, malformed, stale or of another schema."""


def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def job_fingerprint(job) -> dict:
    """Where the job came from and a hash of it: the file's bytes, or a built-in's definition."""
    src = job.source or ""
    if src.startswith("builtin:") or not src:
        return {"source": src or f"builtin:{job.mold.builtin}", "sha256": _sha256_bytes(
            repr(job).encode())}  # fmt: skip
    p = Path(src).resolve()
    return {"source": str(p), "sha256": _sha256_bytes(p.read_bytes())}


def mold_fingerprint(job, mold: Mold) -> dict:
    """Where the mold came from and a hash of its geometry.

    A mesh file is hashed as bytes with its units and flange; a built-in mold, whose geometry
    is code, by its heights on a 101 x 101 grid over its footprint (to a nanometre).
    """
    spec = job.mold
    if spec.file is not None:
        p = Path(spec.file).resolve()
        head = f"{spec.units}|{spec.flange_m!r}|".encode()
        return {"source": str(p), "sha256": _sha256_bytes(head + p.read_bytes())}
    fp = mold.footprint
    u = np.linspace(fp.u_min, fp.u_max, 101)
    v = np.linspace(fp.v_min, fp.v_max, 101)
    xy = np.stack(np.meshgrid(u, v, indexing="ij"), axis=-1).reshape(-1, 2)
    h = np.round(np.asarray(mold.height(xy), float) * 1e9).astype(np.int64)
    return {"source": f"builtin:{mold.name}", "sha256": _sha256_bytes(h.tobytes())}


def _matrix(T: np.ndarray) -> list:
    return np.round(np.asarray(T, float), 9).tolist()


def manifest(job, mold: Mold, plan: MotionPlan, extra: dict | None = None) -> dict:
    """``plan.json``: everything about the plan but the sampled trajectories."""
    roller: Roller = plan.tools["drape"]
    gripper: Gripper = plan.tools["grasp1"]
    robots = {}
    for name in ROBOTS:
        tool = plan.tools[name]
        robots[name] = {
            "T_mold_robot": _matrix(plan.T_mold_robot[name]),
            "tool": "roller" if isinstance(tool, Roller) else "gripper",
            "home_q_rad": [round(float(v), 9) for v in plan.timelines[name].q_home],
        }
    p = job.process
    out = {
        "schema": SCHEMA,
        "frame": "mold frame (mold at the origin, z up, table top at z = 0), SI units",
        "job": {"name": job.name, **job_fingerprint(job)},
        "mold": {"name": mold.name, **mold_fingerprint(job, mold)},
        "robots": robots,
        "roller": {
            "radius_m": roller.radius_m,
            "width_m": roller.width_m,
            "T_flange_axle": _matrix(roller.T_flange_axle),
        },
        "gripper": {
            "T_flange_tcp": _matrix(gripper.T_flange_tcp),
            "opening_m": gripper.opening_m,
        },
        "process": {
            "roller_speed_mps": p.roller_speed_mps,
            "drape_force_n": p.drape_force_n,
            "stiffness_n_m": list(p.impedance_stiffness_n_m),
            "air_c": p.air_temperature_c,
        },
        "limits": plan.limits.to_json(),
        "schedule": plan.schedule(),
        "gripper_events": [
            {
                "robot": e.robot,
                "stage": e.stage,
                "t_s": round(e.t_s, 6),
                "command": e.command,
                "duration_s": e.duration_s,
            }
            for e in plan.events
        ],  # fmt: skip
        "cycle_time_s": round(plan.cycle_time_s, 6),
        "lifts_skipped": list(plan.lifts_skipped),
        "regrasps": [dict(r) for r in plan.regrasps],
        "trajectories": "trajectories.npz",
    }
    if extra:
        out.update(extra)
    return out


def plan_knots(plan: MotionPlan) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Each robot's knots on the shared clock, every robot's ending at the cycle time."""
    return {name: timeline_knots(plan.timelines[name].pieces) for name in ROBOTS}


def write_bundle(folder: Path, man: dict, knots: dict) -> None:
    """Write ``plan.json`` and ``trajectories.npz`` into ``folder``."""
    folder = Path(folder)
    arrays = {}
    for name, (t, q, qd) in knots.items():
        arrays[f"{name}_t"], arrays[f"{name}_q"], arrays[f"{name}_qd"] = t, q, qd
    with open(folder / "trajectories.npz", "wb") as f:
        np.savez_compressed(f, **arrays)
    (folder / "plan.json").write_text(json.dumps(man, indent=1))


@dataclass(frozen=True)
class Bundle:
    """A plan bundle read back and checked.

    Attributes:
        folder: where it is.
        manifest: ``plan.json``.
        knots: per robot, ``(t (n,), q (n, 7), qd (n, 7))``.
        limits: the limits it was planned under.
    """

    folder: Path
    manifest: dict
    knots: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    limits: MotionLimits

    def T_mold_robot(self, name: str) -> np.ndarray:
        """The base pose of robot ``name`` in the mold frame (4, 4)."""
        return np.array(self.manifest["robots"][name]["T_mold_robot"], float)


def load_bundle(folder: str | Path, check_sources: bool = True) -> Bundle:
    """Read a plan bundle, refusing one that cannot be run as it is.

    Args:
        folder: the bundle's folder.
        check_sources: also check that the job file and mold still hash as when planned.

    Raises:
        BundleError: one line naming what is wrong and what to do.
    """
    folder = Path(folder)
    again = f"plan it again with 'layup plan ... --out {folder}'"
    if not folder.is_dir():
        raise BundleError(f"plan bundle '{folder}' is not a folder")
    path = folder / "plan.json"
    if not path.is_file():
        raise BundleError(f"plan bundle '{folder}' has no plan.json; {again}")
    try:
        man = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise BundleError(f"{path}: not readable JSON ({exc}); {again}") from None
    if not isinstance(man, dict):
        raise BundleError(f"{path}: the manifest must be a JSON object; {again}")
    schema = man.get("schema")
    if not isinstance(schema, int) or isinstance(schema, bool):
        raise BundleError(f"{path}: 'schema' must be an integer, got {schema!r}; {again}")
    if schema != SCHEMA:
        raise BundleError(
            f"{path}: unknown schema {schema}; this layup reads schema {SCHEMA}: {again}"
        )
    for key in ("job", "mold", "robots", "limits", "schedule", "cycle_time_s", "roller"):
        if key not in man:
            raise BundleError(f"{path}: missing '{key}'; {again}")
    missing = [r for r in ROBOTS if r not in man["robots"]]
    if missing:
        raise BundleError(f"{path}: no robot {', '.join(missing)} in 'robots'; {again}")
    bad = sorted({e.get("action") for e in man["schedule"]} - set(ACTIONS))
    if bad:
        raise BundleError(f"{path}: unknown schedule actions {bad}; known: {list(ACTIONS)}")
    try:
        limits = MotionLimits.from_json(man["limits"])
    except LayupError as exc:
        raise BundleError(f"{path}: {exc}") from None
    npz = folder / man.get("trajectories", "trajectories.npz")
    if not npz.is_file():
        raise BundleError(f"plan bundle '{folder}' has no {npz.name}; {again}")
    try:
        with np.load(npz) as data:
            arrays = {k: np.array(data[k]) for k in data.files}
    except (OSError, ValueError) as exc:
        raise BundleError(f"{npz}: not a readable NPZ ({exc}); {again}") from None
    cycle = float(man["cycle_time_s"])
    knots = {}
    for r in ROBOTS:
        keys = (f"{r}_t", f"{r}_q", f"{r}_qd")
        if any(k not in arrays for k in keys):
            raise BundleError(f"{npz}: no {', '.join(keys)}; {again}")
        t, q, qd = (arrays[k] for k in keys)
        n = len(t)
        if t.ndim != 1 or n < 2 or q.shape != (n, 7) or qd.shape != (n, 7):
            raise BundleError(f"{npz}: {r}'s arrays must be (n,), (n, 7), (n, 7); {again}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.diff(t) > 0)):
            raise BundleError(f"{npz}: {r}'s knots must be finite with increasing times")
        if abs(t[0]) > 1e-9 or abs(t[-1] - cycle) > 1e-6:
            raise BundleError(
                f"{npz}: {r}'s trajectory spans {t[0]:g}-{t[-1]:g} s, not 0-{cycle:g} s "
                f"(the cycle time); {again}"
            )
        knots[r] = (t, q, qd)
    if check_sources:
        _check_sources(man, folder, again)
    return Bundle(folder, man, knots, limits)


def bundle_job(man: dict):
    """``(the job file's job, the job the bundle was planned for)`` from a manifest.

    They differ for one ply of a laminate (``ply.index`` in the manifest): that ply's job,
    on the stack below it.

    Raises:
        BundleError: the job file is gone. LayupError: it no longer loads.
    """
    from plans.job import builtin_job, load_job

    src = man["job"].get("source", "")
    if src.startswith("builtin:"):
        job = builtin_job(src.split(":", 1)[1])
    else:
        if not Path(src).is_file():
            raise BundleError(f"the job file '{src}' the bundle was planned from is gone")
        job = load_job(src)
    ply = man.get("ply")
    if isinstance(ply, dict) and isinstance(ply.get("index"), int):
        return job, job.ply_job(ply["index"])
    return job, job


def _check_sources(man: dict, folder: Path, again: str) -> None:
    """Refuse a bundle whose job file or mold changed since it was planned."""
    src = man["job"].get("source", "")
    try:
        whole, job = bundle_job(man)
        now = job_fingerprint(whole)
    except BundleError:
        raise
    except LayupError as exc:
        raise BundleError(f"the bundle's job no longer loads: {exc}") from None
    if now["sha256"] != man["job"].get("sha256"):
        raise BundleError(
            f"the job '{src}' changed since the bundle was planned (hash mismatch); {again}"
        )
    try:
        mold = job.mold.load()
        m = mold_fingerprint(job, mold)
    except (LayupError, OSError) as exc:
        raise BundleError(f"the bundle's mold no longer loads: {exc}") from None
    if m["sha256"] != man["mold"].get("sha256"):
        raise BundleError(
            f"the mold '{m['source']}' changed since the bundle was planned (hash mismatch); "
            f"{again}"
        )


# --- laminates ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Laminate:
    """A laminate's bundle read back: its manifest and each ply's bundle, in laying order."""

    folder: Path
    manifest: dict
    plies: tuple[Bundle, ...]


def is_laminate(folder: str | Path) -> bool:
    """Whether ``folder`` holds a laminate's bundle (its manifest) rather than one ply's."""
    return (Path(folder) / LAMINATE_MANIFEST).is_file()


def write_laminate(folder: Path, man: dict) -> dict:
    """Write the laminate manifest (its plies' bundles are already in ``folder``); return it."""
    out = {
        "schema": LAMINATE_SCHEMA,
        "kind": "laminate",
        "frame": "mold frame (mold at the origin, z up, table top at z = 0), SI units",
        **man,
    }
    (Path(folder) / LAMINATE_MANIFEST).write_text(json.dumps(out, indent=1))
    return out


def load_laminate(folder: str | Path, check_sources: bool = True) -> Laminate:
    """Read a laminate's bundle: its manifest, then every ply's bundle (:func:`load_bundle`).

    Raises:
        BundleError: one line naming what is wrong and what to do.
    """
    folder = Path(folder)
    again = f"plan it again with 'layup plan ... --out {folder}'"
    path = folder / LAMINATE_MANIFEST
    if not path.is_file():
        raise BundleError(f"'{folder}' has no {LAMINATE_MANIFEST}; {again}")
    try:
        man = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise BundleError(f"{path}: not readable JSON ({exc}); {again}") from None
    if not isinstance(man, dict) or man.get("schema") != LAMINATE_SCHEMA:
        got = man.get("schema") if isinstance(man, dict) else None
        raise BundleError(
            f"{path}: unknown schema {got!r}; this layup reads laminate schema "
            f"{LAMINATE_SCHEMA}: {again}"
        )
    plies = man.get("plies")
    if not isinstance(plies, list) or not plies:
        raise BundleError(f"{path}: 'plies' must list the plies' bundles; {again}")
    bundles = []
    for i, p in enumerate(plies):
        if not isinstance(p, dict) or p.get("index") != i or not isinstance(p.get("bundle"), str):
            raise BundleError(f"{path}: ply entry {i} must have index {i} and its bundle; {again}")
        sub = folder / p["bundle"]
        b = load_bundle(sub, check_sources)
        if b.manifest.get("ply", {}).get("index") != i:
            raise BundleError(f"{sub}/plan.json is not ply {i + 1}'s plan; {again}")
        bundles.append(b)
    return Laminate(folder, man, tuple(bundles))
