"""Files of a cell placement: placements JSON, verified joint paths (NPZ), a top-view picture.

Writes into a folder it is given; it computes nothing about placement itself.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from plans.placement.cell import CellPlacement  # noqa: E402

if TYPE_CHECKING:
    from plans.drape.result import DrapeResult
    from plans.mold import Mold


REACH_M = 0.82  # iiwa 14 R820: reach of the flange from axis 2
SHOULDER_M = 0.36
COLOURS = {"drape": "tab:red", "grasp1": "tab:blue", "grasp2": "tab:green"}


def save_placements(cell: CellPlacement, path: str | Path) -> None:
    """Write ``placements.json``: ``T_mold_robot`` (4x4, m) and figures for every robot."""
    out = {
        "frame": "mold frame (mold at the origin, z up, table top at z = 0), metres",
        **cell.summary(),
        "T_mold_robot": {
            r.name: np.round(r.evaluation.placement.T_mold_robot, 9).tolist() for r in cell.robots
        },
    }
    Path(path).write_text(json.dumps(out, indent=1))


def save_joint_paths(cell: CellPlacement, path: str | Path) -> None:
    """Write the verified joint paths: ``<robot>_path_<k>`` arrays (n_k, 7) in rad.

    Also each robot's ``T_mold_robot``, the stages of its waypoints and, per path, which of
    the task's frame variants was solved.
    """
    arrays = {}
    for r in cell.robots:
        for k, Q in enumerate(r.evaluation.q):
            arrays[f"{r.name}_path_{k}"] = np.asarray(Q)
        arrays[f"{r.name}_T_mold_robot"] = r.evaluation.placement.T_mold_robot
        arrays[f"{r.name}_waypoint_stages"] = r.task.waypoint_stages
        # 1 where a stroke was solved with the roller turned half a turn (task alternatives),
        # 2 (3) where with TCPs assigned for the placement (on the turned frames); the TCPs
        # used are saved per path.
        arrays[f"{r.name}_variants"] = np.array(r.evaluation.variants, dtype=np.int8)
        for k, T in enumerate(r.evaluation.T_flange_tcp):
            arrays[f"{r.name}_tcp_{k}"] = np.asarray(T)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def plot_layout(mold: Mold, result: DrapeResult, cell: CellPlacement, path: str | Path) -> None:
    """Top view of the cell: mold footprint, drape paths, bases with reach and yaw, grasps."""
    fig, ax = plt.subplots(figsize=(8, 8))
    fp = mold.footprint
    ax.add_patch(
        Rectangle(
            (fp.u_min, fp.v_min),
            fp.u_max - fp.u_min,
            fp.v_max - fp.v_min,
            facecolor="0.9",
            edgecolor="0.3",
            label=f"mold {mold.name}",
        )
    )
    for k, p in enumerate(result.paths):
        ax.plot(
            p.positions[:, 0],
            p.positions[:, 1],
            color="0.45",
            lw=0.6,
            label="drape paths" if k == 0 else None,
        )
    for r in cell.robots:
        pl = r.evaluation.placement
        c = COLOURS.get(r.name, "k")
        # Horizontal reach at the mold's height: the flange sphere about the shoulder.
        dz = SHOULDER_M + pl.z_m - 0.5 * mold.height_m
        reach = math.sqrt(max(REACH_M**2 - dz**2, 0.0))
        ax.add_patch(Circle(pl.xy, reach, fill=False, ls="--", color=c, lw=1.0))
        ax.add_patch(Circle(pl.xy, 0.1, color=c, alpha=0.8))
        ax.arrow(
            pl.x_m,
            pl.y_m,
            0.18 * math.cos(pl.yaw_rad),
            0.18 * math.sin(pl.yaw_rad),
            width=0.008,
            color=c,
        )
        tag = "verified" if r.evaluation.verified else "NOT verified"
        ax.annotate(
            f"{r.name}\n({pl.x_m:.2f}, {pl.y_m:.2f}) m, {math.degrees(pl.yaw_rad):.0f} deg\n{tag}",
            pl.xy,
            xytext=(0, -38),
            textcoords="offset points",
            ha="center",
            fontsize=8,
            color=c,
        )
        if r.name != "drape":
            P = np.concatenate([T[:, :3, 3] for T in r.task.T_mold_waypoints])
            ax.scatter(P[:, 0], P[:, 1], s=8, color=c, marker="x", label=f"{r.name} grasps")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"cell layout, mold {mold.name}: bases, reach at mold height (dashed), yaw (arrows)"
    )
    ax.legend(loc="upper right", fontsize=8)
    xy = np.array([r.evaluation.placement.xy for r in cell.robots])
    lo = np.minimum(xy.min(axis=0), [fp.u_min, fp.v_min]) - 0.35
    hi = np.maximum(xy.max(axis=0), [fp.u_max, fp.v_max]) + 0.35
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
