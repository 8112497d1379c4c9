"""Pictures of planning results (PNG via matplotlib's Agg backend).

Plotting only: every function takes results that were already computed and writes a file.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from plans.drape.result import DrapeResult  # noqa: E402
from plans.mold import Mold  # noqa: E402

if TYPE_CHECKING:
    from plans.grasp.problem import GraspProblem


_ROBOT_COLOURS = ("tab:orange", "tab:purple")


def _cells(nodes: np.ndarray) -> np.ndarray:
    """Quads ``(cells, 4, 3)`` of a net ``(rows, cols, 3)``."""
    q = np.stack([nodes[:-1, :-1], nodes[:-1, 1:], nodes[1:, 1:], nodes[1:, :-1]], axis=2)
    return q.reshape(-1, 4, 3)


def plot_drape(mold: Mold, result: DrapeResult, path: str | Path) -> None:
    """Write the drape picture: top view and 3-D view of the draped ply on the mold.

    Cells are coloured by absolute shear; black lines are stage boundaries, the dashed line
    the virtual partition, thin coloured lines the drape paths, dots the grasp points.
    """
    nodes = result.drape.nodes
    shear_deg = np.degrees(np.abs(result.drape.shear)).ravel()
    # Scale to the shear present (the locking angle would wash out a mild drape).
    vmax = min(
        math.degrees(result.locking_angle_rad), max(5.0, 1.1 * float(shear_deg.max(initial=0.0)))
    )
    cmap = plt.get_cmap("viridis")
    norm = matplotlib.colors.Normalize(0.0, vmax)
    fig = plt.figure(figsize=(15, 6.5), dpi=110)
    m = result.metrics()
    fig.suptitle(
        f"Drape of job '{result.job_name}' on mold {mold.name}: {m['rows']} x {m['cols']} "
        f"nodes, link {m['link_mm']:g} mm, shear max {m['max_shear_deg']:.2f} deg / mean "
        f"{m['mean_shear_deg']:.2f} deg, {m['stages']} stages, {m['drape_paths']} drape paths",
        fontsize=11,
    )

    # --- top view -----------------------------------------------------------------------
    ax = fig.add_subplot(1, 2, 1)
    fp = mold.footprint
    gx, gy = np.meshgrid(np.linspace(fp.u_min, fp.u_max, 240), np.linspace(fp.v_min, fp.v_max, 240))
    gz = mold.height(np.column_stack([gx.ravel(), gy.ravel()])).reshape(gx.shape)
    ax.contourf(gx * 1e3, gy * 1e3, gz * 1e3, levels=20, cmap="Greys", alpha=0.55)
    ax.contour(gx * 1e3, gy * 1e3, gz * 1e3, levels=10, colors="0.55", linewidths=0.4)
    cells = _cells(nodes)
    ax.add_collection(
        PolyCollection(
            cells[:, :, :2] * 1e3,
            array=shear_deg,
            cmap=cmap,
            norm=norm,
            edgecolors="0.25",
            linewidths=0.3,
            alpha=0.85,
        )
    )
    # Stage boundaries: the half-way levels of the stage number over the (curvilinear) net.
    n_st = result.expert.n_stages
    if n_st > 1:
        ax.contour(
            nodes[..., 0] * 1e3,
            nodes[..., 1] * 1e3,
            result.expert.stage,
            levels=np.arange(1, n_st) + 0.5,
            colors="k",
            linewidths=1.2,
        )
    # Nodes on the partition line, in grid order (along a row or column of the net).
    line = nodes[result.expert.partition == -1]
    if len(line):
        ax.plot(line[:, 0] * 1e3, line[:, 1] * 1e3, "w--", lw=2.0, label="virtual partition")
    stage_cmap = plt.get_cmap("turbo")
    for p in result.paths:
        ax.plot(
            p.positions[:, 0] * 1e3,
            p.positions[:, 1] * 1e3,
            lw=0.8,
            color=stage_cmap(p.stage / max(1, result.expert.n_stages)),
        )
    for robot in (0, 1):
        g = np.array([gp.position for gp in result.expert.grasp_points_of(robot)])
        if len(g):
            ax.plot(
                g[:, 0] * 1e3,
                g[:, 1] * 1e3,
                "o",
                ms=4,
                color=_ROBOT_COLOURS[robot],
                label=f"grasp points, grasp{robot + 1}",
            )
    ax.set_xlim(fp.u_min * 1e3, fp.u_max * 1e3)
    ax.set_ylim(fp.v_min * 1e3, fp.v_max * 1e3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title("top view: shear, stages (black), partition, drape paths (by stage)", fontsize=9)
    ax.legend(loc="lower left", fontsize=7, framealpha=0.8)
    fig.colorbar(
        matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="|shear| (deg)", shrink=0.8
    )

    # --- 3-D view -------------------------------------------------------------------------
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    # A coarse grid of the mold's top is enough for context.
    sx, sy = np.meshgrid(np.linspace(fp.u_min, fp.u_max, 60), np.linspace(fp.v_min, fp.v_max, 60))
    sz = mold.height(np.column_stack([sx.ravel(), sy.ravel()])).reshape(sx.shape)
    ax3.plot_surface(sx * 1e3, sy * 1e3, sz * 1e3, color="0.75", alpha=0.35, linewidth=0)
    lifted = cells * 1e3 + np.array([0.0, 0.0, 0.6])
    ax3.add_collection3d(
        Poly3DCollection(
            lifted, facecolors=cmap(norm(shear_deg)), edgecolors="0.2", linewidths=0.2, alpha=0.95
        )
    )
    for p in result.paths[:: max(1, len(result.paths) // 60)]:
        ax3.plot(
            *(p.positions.T * 1e3),
            lw=0.7,
            color=stage_cmap(p.stage / max(1, result.expert.n_stages)),
        )
    ax3.set_xlim(fp.u_min * 1e3, fp.u_max * 1e3)
    ax3.set_ylim(fp.v_min * 1e3, fp.v_max * 1e3)
    ax3.set_zlim(0, max(mold.height_m, 1e-3) * 1e3)
    span = np.array([fp.u_max - fp.u_min, fp.v_max - fp.v_min, max(mold.height_m, 0.02)])
    ax3.set_box_aspect(span / span.max())
    ax3.set_xlabel("x (mm)")
    ax3.set_ylabel("y (mm)")
    ax3.set_zlabel("z (mm)")
    ax3.view_init(elev=32, azim=-58)
    ax3.set_title("draped ply on the mold", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_grasp_strip(mold: Mold, problem: GraspProblem, plan, path: str | Path) -> None:
    """Write the stage strip of a grasp plan, like the paper's Fig. 19.

    One panel per stage with the shared ply under the final grasps: conformed particles blue,
    unconformed green, unconformed particles touching the mold red, grasp locations magenta.
    """
    n = len(plan.combined)
    ncol = min(4, n)
    nrow = int(math.ceil(n / ncol))
    fig = plt.figure(figsize=(4.2 * ncol, 3.6 * nrow), dpi=90)
    fp = mold.footprint
    sx, sy = np.meshgrid(np.linspace(fp.u_min, fp.u_max, 28), np.linspace(fp.v_min, fp.v_max, 28))
    sz = mold.height(np.column_stack([sx.ravel(), sy.ravel()])).reshape(sx.shape)
    top = max(mold.height_m + problem.settings.max_height_m, 0.05)
    for k, c in enumerate(plan.combined):
        ax = fig.add_subplot(nrow, ncol, k + 1, projection="3d")
        ax.plot_wireframe(sx * 1e3, sy * 1e3, sz * 1e3, color="0.7", linewidth=0.3)
        x = c.positions.reshape(-1, 3) * 1e3
        conformed = (problem.stage < c.stage).ravel()
        touching = c.colliding.ravel()
        free = ~conformed & ~touching
        ax.scatter(*x[conformed].T, s=3, c="tab:blue", depthshade=False)
        ax.scatter(*x[free].T, s=3, c="tab:green", depthshade=False)
        if touching.any():
            ax.scatter(*x[touching].T, s=6, c="red", depthshade=False)
        let_go = []
        for r, seq in enumerate(plan.robots):
            g = seq[k]
            if g.nodes is None:  # the robot has let go of the ply
                let_go.append(str(r + 1))
                continue
            ax.scatter(*(g.location * 1e3), s=40, c="magenta", marker="o", depthshade=False)
            ax.text(*(g.location * 1e3), f" {r + 1}:{g.action[0]}", fontsize=6)
        ax.set_xlim(fp.u_min * 1e3, fp.u_max * 1e3)
        ax.set_ylim(fp.v_min * 1e3, fp.v_max * 1e3)
        ax.set_zlim(0, top * 1e3)
        span = np.array([fp.u_max - fp.u_min, fp.v_max - fp.v_min, top])
        ax.set_box_aspect(span / span.max())
        ax.view_init(elev=25, azim=-60)
        released = f", robot {' and '.join(let_go)} let go" if let_go else ""
        ax.set_title(
            f"stage {c.stage}: E {c.energy_j * 1e3:.1f} mJ, touching {c.n_colliding}{released}",
            fontsize=8,
        )
        ax.tick_params(labelsize=5)
    fig.suptitle(
        "grasp plan: conformed (blue), unconformed (green), touching the mold (red), "
        "grasp locations (magenta; g grasp, h hold, r reposition/regrasp)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_grasp_energy(problem: GraspProblem, plan, path: str | Path) -> None:
    """Write the energy-versus-stage plot of a grasp plan (each robot's and the shared ply)."""
    fig, ax = plt.subplots(1, 2, figsize=(11, 4), dpi=100)
    stages = [c.stage for c in plan.combined]
    for r, seq in enumerate(plan.robots):
        ax[0].plot(
            stages,
            [g.energy_j * 1e3 for g in seq],
            "o-",
            color=_ROBOT_COLOURS[r],
            label=f"grasp{r + 1} (own partition)",
        )
    ax[0].plot(stages, [c.energy_j * 1e3 for c in plan.combined], "k.-", label="shared ply")
    for r, seq in enumerate(plan.robots):
        let_go = next((g.stage for g in seq if g.nodes is None), None)
        if let_go is not None:
            ax[0].axvline(let_go - 0.5 + 0.04 * r, color=_ROBOT_COLOURS[r], ls=":", lw=1.2,
                          label=f"grasp{r + 1} lets go")  # fmt: skip
    ax[0].set_xlabel("stage")
    ax[0].set_ylabel("energy (mJ)")
    ax[0].set_title("ply energy by stage")
    ax[0].legend(fontsize=8)
    ax[1].bar(stages, [c.n_colliding for c in plan.combined], color="tab:red")
    ax[1].set_xlabel("stage")
    ax[1].set_ylabel("particles touching the mold")
    ax[1].set_title("unconformed particles touching the mold (shared ply)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
