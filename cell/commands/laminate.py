"""A laminate planned ply by ply on a process pool or a Dask cluster, into one bundle.

Each ply is planned by :func:`plan_ply` wherever the engine runs it, from its job alone (the
stack surface is computed there), and comes back as its sub-bundle's files; this process
writes them and the manifest. The engines differ only in where the calls run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing as mp
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from plans.errors import InfeasibleError, LayupError
from plans.grasp import GRASP_TIME_LIMIT_S
from plans.job import Job
from plans.laminate import check_ply_fits, ply_seed

#: Processes of each ply's placement and grasp searches, wherever it is planned. A plan
#: depends on it (the placement's IK is warm-started along the chunks the paths are cut
#: into; one D ply: cycle 360 s with 1, 408 s with 2), so it is fixed, and the engine's
#: workers plan plies side by side instead.
PLY_SEARCH_WORKERS = 1
#: Seeds a ply is planned with, one after the other, before its refusal is taken.
SEED_ATTEMPTS = 3
#: The Dask configuration every worker that plans a ply needs: its process must not be a
#: daemon, because the placement and grasp searches and the pictures fork processes.
DASK_CONFIG = {"distributed.worker.daemon": False}


@dataclass(frozen=True)
class PlyTask:
    """One ply to plan: its single-ply job (on its stack), its index, seed and limits."""

    job: Job
    index: int
    seed: int
    base_seed: int = 0
    time_limit_s: float = 30.0
    grasp_time_limit_s: float = GRASP_TIME_LIMIT_S
    workers: int = PLY_SEARCH_WORKERS


def _for_ply(exc: LayupError, k: int, seeds: int = 0) -> LayupError:
    """The same error, saying which ply it is about (and how many seeds were tried)."""
    tried = f" ({seeds} seeds tried)" if seeds > 1 else ""
    msg = f"ply {k + 1}{tried}: {exc}"
    try:
        return type(exc)(msg)
    except TypeError:
        return LayupError(msg)


def check_ply(task: PlyTask, laminate: Job) -> dict:
    """The fit check of one ply (seconds: its stack and its net's drape)."""
    return check_ply_fits(laminate, task.index)


def plan_ply(task: PlyTask) -> dict:
    """Plan one ply and return its sub-bundle as ``{"files": {name: bytes}, ...}``.

    The files travel back as bytes so that a worker on another machine needs no shared
    folder; the job's file is not read here (the caller writes its fingerprint).
    """
    from cell.commands.plan import plan_cell, write_plan

    t0 = time.perf_counter()
    # The searches are random: a seed that finds no plan is not proof there is none, so a
    # ply gets its next seeds (fixed by the job's seed and its index, as the first).
    seeds = [task.seed] + [ply_seed(task.base_seed, task.index, j)
                           for j in range(1, SEED_ATTEMPTS)]  # fmt: skip
    for attempt, seed in enumerate(seeds):
        try:
            pc = plan_cell(task.job, task.time_limit_s, task.grasp_time_limit_s, seed,
                           workers=task.workers)  # fmt: skip
            break
        except InfeasibleError as exc:
            if attempt + 1 == len(seeds):
                raise _for_ply(exc, task.index, len(seeds)) from None
        except LayupError as exc:
            raise _for_ply(exc, task.index) from None
    task = dataclasses.replace(task, seed=seed)
    with tempfile.TemporaryDirectory(prefix="layup-ply-") as d:
        man = write_plan(Path(d), pc, {"ply": _ply_entry(task) | {"seed_attempt": attempt}})
        files = {f.name: f.read_bytes() for f in sorted(Path(d).iterdir()) if f.is_file()}
    return {
        "index": task.index,
        "files": files,
        "seed": seed,
        "cycle_time_s": man["cycle_time_s"],
        "planning_s": man["planning_s"],
        "wall_s": time.perf_counter() - t0,
    }


def _ply_entry(task: PlyTask) -> dict:
    return {
        "index": task.index,
        "offset_m": round(task.job.mold.offset_m, 9),
        "seed": task.seed,
        "fiber_angle_rad": round(task.job.ply.fiber_angle_rad, 12),
    }


# --- engines ---------------------------------------------------------------------------------
class Engine:
    """Where the plies are planned: ``map`` runs ``fn`` over ``items``, results in order."""

    name = "engine"
    workers = 1

    def map(self, fn: Callable, items: Sequence, *args) -> list:
        """Return ``[fn(item, *args) for item in items]``, stopping at the first error."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the workers."""

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalEngine(Engine):
    """A process pool on this machine (``workers`` processes; 1: in this process)."""

    name = "local"

    def __init__(self, workers: int):
        self.workers = max(1, int(workers))
        self._pool: ProcessPoolExecutor | None = None

    def map(self, fn: Callable, items: Sequence, *args) -> list:
        """Run on the pool; on an error the rest is cancelled and the pool's workers ended."""
        if self.workers == 1:
            return [fn(item, *args) for item in items]
        if self._pool is None:
            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx)
        futures = [self._pool.submit(fn, item, *args) for item in items]
        try:
            return [f.result() for f in futures]
        except BaseException:
            for f in futures:
                f.cancel()
            self._kill()
            raise

    def _kill(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # The executor has no way to stop a call under way; its processes are ours to end.
        for p in list(getattr(pool, "_processes", {}).values()):
            p.terminate()
        pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        """Shut the pool down."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)


class DaskEngine(Engine):
    """A Dask cluster: ``auto`` starts a local one of ``workers`` processes, else its address.

    Raises:
        LayupError: Dask is not installed, or the scheduler does not answer.
    """

    name = "dask"

    def __init__(self, address: str, workers: int = 2, timeout_s: float = 10.0):
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError:
            raise LayupError(
                "--cluster needs Dask: pip install 'layup[cluster]' (dask[distributed])"
            ) from None
        self._cluster = None
        t0 = time.perf_counter()
        # Its start-up and shut-down chatter is not the planner's to show.
        logging.getLogger("distributed").setLevel(logging.WARNING)
        with dask.config.set(DASK_CONFIG):
            if address == "auto":
                self._cluster = LocalCluster(
                    n_workers=max(1, workers),
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=logging.WARNING,
                )
                target = self._cluster
            else:
                target = address
            try:
                self._client = Client(target, timeout=timeout_s)
            except (OSError, TimeoutError) as exc:
                self.close()
                raise LayupError(
                    f"--cluster {address}: no Dask scheduler answers there ({exc}); start one "
                    "with 'dask scheduler' and workers with 'dask worker ADDRESS', or use auto"
                ) from None
        info = self._client.scheduler_info()
        self.workers = max(1, sum(w.get("nthreads", 1) for w in info["workers"].values()))
        self.address = self._client.scheduler.address
        self.start_s = time.perf_counter() - t0

    def map(self, fn: Callable, items: Sequence, *args) -> list:
        """Run on the cluster, one task per item; on an error the rest is cancelled."""
        futures = [self._client.submit(fn, item, *args, pure=False) for item in items]
        try:
            return self._client.gather(futures)
        except BaseException:
            self._client.cancel(futures)
            raise

    def close(self) -> None:
        """Disconnect, and stop a cluster started here."""
        client = getattr(self, "_client", None)
        if client is not None:
            client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None


def make_engine(cluster: str | None, workers: int) -> Engine:
    """The engine ``layup plan`` asked for: a pool here, or ``--cluster ADDRESS|auto``."""
    if cluster:
        return DaskEngine(cluster, workers)
    return LocalEngine(workers)


def default_workers(n_plies: int) -> int:
    """One ply per core, at most two (the planning PC's cores), at most one per ply."""
    return max(1, min(2, os.cpu_count() or 1, n_plies))


# --- the laminate ------------------------------------------------------------------------------
def ply_tasks(job: Job, seed: int, time_limit_s: float,
              grasp_time_limit_s: float) -> list[PlyTask]:  # fmt: skip
    """Every ply's task; the job's file is left out (a worker may not have it)."""
    out = []
    for k in range(len(job.plies)):
        pj = dataclasses.replace(job.ply_job(k), source=None)
        out.append(PlyTask(pj, k, ply_seed(seed, k), seed, time_limit_s, grasp_time_limit_s))
    return out


def refuse_unplannable(job: Job) -> None:
    """Refuse plies the planner cannot plan (a polygon outline), once they are checked."""
    for k, lp in enumerate(job.plies):
        if lp.outline_xy is not None:
            raise LayupError(
                f"{lp.where}: ply {k + 1}'s polygon outline fits its stack, but it cannot be "
                "planned yet (the grasp search and placement take a rectangular net); give "
                "it width_mm and length_mm"
            )


def plan_laminate(job: Job, folder: Path, engine: Engine, seed: int = 0,
                  time_limit_s: float = 30.0, grasp_time_limit_s: float = GRASP_TIME_LIMIT_S,
                  say=None) -> dict:  # fmt: skip
    """Plan every ply of ``job`` on ``engine`` into ``folder``; return the laminate manifest.

    First every ply's fit on its stack is checked (seconds), so that a ply that does not
    fit is refused before minutes are spent on the others; then the plies are planned.
    """
    from plans.motion.bundle import job_fingerprint, mold_fingerprint, write_laminate

    say = say or (lambda msg: None)
    tasks = ply_tasks(job, seed, time_limit_s, grasp_time_limit_s)
    t0 = time.perf_counter()
    engine.map(check_ply, tasks, job)
    refuse_unplannable(job)
    say(f"the {len(tasks)} plies fit their stack; planning them ({engine.name}, "
        f"{engine.workers} workers)")  # fmt: skip
    results = engine.map(plan_ply, tasks)
    wall = time.perf_counter() - t0
    fp = job_fingerprint(job)
    plies = []
    for task, res in zip(tasks, results, strict=True):
        sub = folder / f"ply-{task.index + 1:02d}"
        sub.mkdir()
        for name, data in res["files"].items():
            if name == "plan.json":
                man = json.loads(data)
                man["job"] = {"name": task.job.name, **fp}
                data = json.dumps(man, indent=1).encode()
            (sub / name).write_bytes(data)
        lp = job.plies[task.index]
        plies.append({
            "index": task.index,
            "bundle": sub.name,
            "fiber_angle_rad": round(lp.ply.fiber_angle_rad, 12),
            "thickness_m": round(lp.thickness_m, 9),
            "offset_m": round(job.stack_offset_m(task.index), 9),
            "seed": res["seed"],
            "cycle_time_s": res["cycle_time_s"],
        })  # fmt: skip
    mold = job.mold.load()
    man = {
        "job": {"name": job.name, **fp},
        "mold": {"name": mold.name, **mold_fingerprint(job, mold)},
        "plies": plies,
        "cycle_time_s": round(sum(p["cycle_time_s"] for p in plies), 6),
        "planning": {
            "engine": engine.name,
            "workers": engine.workers,
            "wall_s": round(wall, 3),
            "per_ply_s": [round(r["wall_s"], 3) for r in results],
        },
    }
    return write_laminate(folder, man)
