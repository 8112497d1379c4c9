"""The full drape of a job: draped net, expert input and drape paths, with metrics and a file.

``drape_job`` runs the pipeline of Sec. 5 for one job; ``DrapeResult`` is what later planning
stages read (from memory or from ``drape.npz``). It does no plotting.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plans import builtin_molds
from plans.drape.kinematic import KinematicDrape, drape_net
from plans.errors import InfeasibleError
from plans.expert import ExpertInput, GraspPoint, expert_input
from plans.job import Job
from plans.mold import Mold
from plans.toolpaths import DrapePath, auto_drape_paths, stroke_paths

log = logging.getLogger(__name__)

FORMAT_VERSION = 1


@dataclass(frozen=True)
class DrapeResult:
    """Everything known about the fully draped ply of one job.

    Attributes:
        job_name: The job's name.
        mold_name: The mold's name.
        drape: The draped net.
        expert: Stages, partition and grasp points.
        paths: Roller strokes, in stage order.
        locking_angle_rad: The material's locking angle, rad.
        gap_m: Distance of each node from the mold surface, ``(rows, cols)``, m.
        elapsed_s: Time taken to compute it, s.
    """

    job_name: str
    mold_name: str
    drape: KinematicDrape
    expert: ExpertInput
    paths: tuple[DrapePath, ...]
    locking_angle_rad: float
    gap_m: np.ndarray
    elapsed_s: float = 0.0
    automatic_paths: bool = field(default=True)

    def metrics(self) -> dict:
        """Summary numbers (degrees, millimetres) for the CLI and reports."""
        shear = np.abs(self.drape.shear)
        rows, cols = self.drape.shape
        return {
            "job": self.job_name,
            "mold": self.mold_name,
            "nodes": rows * cols,
            "rows": rows,
            "cols": cols,
            "link_mm": round(self.drape.link_m * 1e3, 4),
            "max_shear_deg": round(math.degrees(float(shear.max())), 4),
            "mean_shear_deg": round(math.degrees(float(shear.mean())), 4),
            "locking_angle_deg": round(math.degrees(self.locking_angle_rad), 2),
            "cells_over_locking": int((shear > self.locking_angle_rad).sum()),
            "max_surface_gap_mm": float(np.abs(self.gap_m).max() * 1e3),
            "max_link_error": float(np.abs(self.drape.link_errors()).max()),
            "stages": self.expert.n_stages,
            "grasp_points": len(self.expert.grasp_points),
            "grasp_points_per_robot": [len(self.expert.grasp_points_of(r)) for r in (0, 1)],
            "drape_paths": len(self.paths),
            "waypoints": int(sum(len(p.positions) for p in self.paths)),
            "automatic": list(self.expert.automatic)
            + (["drape_paths"] if self.automatic_paths else []),
            "time_s": round(self.elapsed_s, 3),
        }

    # --- file ---------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write ``drape.npz``: node positions in m ``(rows, cols, 3)``, shear in rad, etc."""
        gps = self.expert.grasp_points
        offsets = np.concatenate([[0], np.cumsum([len(p.positions) for p in self.paths])])
        meta = {
            "format_version": FORMAT_VERSION,
            "job": self.job_name,
            "mold": self.mold_name,
            "seed_node": list(self.drape.seed_node),
            "automatic": list(self.expert.automatic),
            "automatic_paths": self.automatic_paths,
        }
        np.savez_compressed(
            path,
            nodes=self.drape.nodes,
            shear=self.drape.shear,
            stage=self.expert.stage.astype(np.int16),
            partition=self.expert.partition.astype(np.int8),
            geodesic=self.expert.geodesic,
            gap=self.gap_m,
            link_m=np.float64(self.drape.link_m),
            fiber_angle_rad=np.float64(self.drape.fiber_angle_rad),
            locking_angle_rad=np.float64(self.locking_angle_rad),
            grasp_nodes=np.array([g.nodes for g in gps], dtype=np.int32).reshape(-1, 2, 2),
            grasp_xyz=np.array([g.position for g in gps]).reshape(-1, 3),
            grasp_robot=np.array([g.robot for g in gps], dtype=np.int8),
            grasp_edge=np.array([g.edge for g in gps], dtype="U5"),
            grasp_last_stage=np.array([g.last_stage for g in gps], dtype=np.int16),
            path_positions=np.concatenate([p.positions for p in self.paths]).reshape(-1, 3),
            path_rotations=np.concatenate([p.rotations for p in self.paths]).reshape(-1, 3, 3),
            path_offsets=offsets.astype(np.int64),
            path_stage=np.array([p.stage for p in self.paths], dtype=np.int16),
            meta=np.array(json.dumps(meta)),
        )

    @classmethod
    def load(cls, path: str | Path) -> DrapeResult:
        """Read a file written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("format_version") != FORMAT_VERSION:
                raise InfeasibleError(
                    f"{path}: drape file format {meta.get('format_version')} is not "
                    f"{FORMAT_VERSION}; re-run 'layup drape'"
                )
            drape = KinematicDrape(
                nodes=z["nodes"],
                link_m=float(z["link_m"]),
                seed_node=tuple(meta["seed_node"]),
                fiber_angle_rad=float(z["fiber_angle_rad"]),
                shear=z["shear"],
            )
            gps = tuple(
                GraspPoint(
                    index=i,
                    nodes=tuple(map(tuple, z["grasp_nodes"][i].tolist())),
                    position=z["grasp_xyz"][i],
                    edge=str(z["grasp_edge"][i]),
                    robot=int(z["grasp_robot"][i]),
                    last_stage=int(z["grasp_last_stage"][i]),
                )
                for i in range(len(z["grasp_robot"]))
            )
            stage = z["stage"].astype(int)
            expert = ExpertInput(
                n_stages=int(stage.max()),
                stage=stage,
                partition=z["partition"],
                geodesic=z["geodesic"],
                grasp_points=gps,
                automatic=tuple(meta["automatic"]),
            )
            off = z["path_offsets"]
            paths = tuple(
                DrapePath(int(s), z["path_positions"][a:b], z["path_rotations"][a:b])
                for s, a, b in zip(z["path_stage"], off[:-1], off[1:], strict=False)
            )
            return cls(
                job_name=meta["job"],
                mold_name=meta["mold"],
                drape=drape,
                expert=expert,
                paths=paths,
                locking_angle_rad=float(z["locking_angle_rad"]),
                gap_m=z["gap"],
                automatic_paths=bool(meta["automatic_paths"]),
            )


def resolve_seed(mold: Mold, seed_xy: tuple[float, float] | None) -> tuple[float, float]:
    """Return the seed point in surface coordinates.

    It is the job's (x, y) on the mold's top or, by default, the top of the mold under the
    centre of its drapable area.
    """
    surface = mold.surface
    rect = surface.drapable
    if seed_xy is None:
        return (0.5 * (rect.u_min + rect.u_max), 0.5 * (rect.v_min + rect.v_max))
    xy = np.array([seed_xy])
    p_mold = np.column_stack([xy, mold.height(xy)])
    p = surface.project_surface(surface.to_surface(p_mold))[0]
    if not rect.contains(np.array(p[0]), np.array(p[1])):
        raise InfeasibleError(
            f"drape.seed_mm ({seed_xy[0] * 1e3:.0f}, {seed_xy[1] * 1e3:.0f}) is outside the "
            f"drapable area of mold '{mold.name}' (the flange is excluded); pick a seed on it"
        )
    return (float(p[0]), float(p[1]))


def drape_job(
    job: Job, mold: Mold | None = None, reach_check: Callable | None = None
) -> tuple[Mold, DrapeResult]:
    """Drape the job's ply on its mold and complete the expert input.

    ``reach_check(mold, points (n, 3), what)``, if given, is called with drape path
    waypoints in the mold frame as soon as some are known (the ends of the automatic
    strokes along the rays, before the rest is computed), then with all of them; it raises
    to refuse targets no robot can reach (:func:`plans.placement.reach.check_reach`).

    Raises:
        MoldError: the mold cannot be loaded or is not a height field under the ply.
        InfeasibleError: the ply cannot be draped or does not fit the drapable area.
        JobError: the expert input does not fit the draped ply.
    """
    t0 = time.perf_counter()
    if mold is None:
        mold = job.mold.load()
    ply = job.ply
    seed_uv = resolve_seed(mold, job.seed_xy)
    drape = drape_net(mold.surface, seed_uv, ply.rows, ply.cols, ply.link_m, ply.fiber_angle_rad)
    surface = mold.surface
    p_s = surface.to_surface(drape.nodes)
    rect = surface.drapable
    outside = ~rect.contains(p_s[..., 0], p_s[..., 1], tol=1e-6)
    if outside.any():
        r, c = np.argwhere(outside)[0]
        over = max(
            rect.u_min - p_s[r, c, 0],
            p_s[r, c, 0] - rect.u_max,
            rect.v_min - p_s[r, c, 1],
            p_s[r, c, 1] - rect.v_max,
        )
        raise InfeasibleError(
            f"ply {ply.width_m * 1e3:.0f} x {ply.length_m * 1e3:.0f} mm does not fit the "
            f"drapable area of mold '{mold.name}' (flange excluded): {int(outside.sum())} "
            f"nodes land off it, e.g. row {r}, col {c} by {over * 1e3:.1f} mm; use a smaller "
            "ply or move drape.seed_mm"
        )
    mold.check_height_field_under(drape.nodes)
    spec = builtin_molds.SPECS.get(mold.name) if mold.source == "builtin" else None
    expert = expert_input(drape, job.expert, spec.stages if spec else None)
    if job.expert.drape_paths is not None:
        paths = stroke_paths(mold, job.expert.drape_paths, job.process)
        automatic_paths = False
    else:
        ends = (
            None
            if reach_check is None
            else (lambda p: reach_check(mold, p, "drape paths' end points"))
        )
        paths = auto_drape_paths(mold, drape, expert.stage, expert.geodesic, job.process, ends)
        automatic_paths = True
    if reach_check is not None and paths:
        reach_check(mold, np.concatenate([p.positions for p in paths]), "drape paths")
    gap = surface.gap_surface(p_s.reshape(-1, 3)).reshape(drape.shape)
    over = np.abs(drape.shear) > job.material.locking_angle_rad
    if over.any():
        log.warning(
            "%d cells shear past the locking angle of %.0f deg (max %.1f deg): the ply will "
            "wrinkle there; consider darts, another fibre angle or another seed",
            int(over.sum()),
            math.degrees(job.material.locking_angle_rad),
            math.degrees(float(np.abs(drape.shear).max())),
        )
    return mold, DrapeResult(
        job_name=job.name,
        mold_name=mold.name,
        drape=drape,
        expert=expert,
        paths=paths,
        locking_angle_rad=job.material.locking_angle_rad,
        gap_m=gap,
        elapsed_s=time.perf_counter() - t0,
        automatic_paths=automatic_paths,
    )


__all__ = ["DrapeResult", "drape_job", "resolve_seed"]
