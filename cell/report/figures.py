"""The run report's pictures as PNG bytes: timelines, force and temperature, ply vs drape.

Each function draws from values already read (``cell.report.run_folder``, ``times``); none
reads files or decides what a number means.
"""

from __future__ import annotations

import io

import numpy as np

from cell.report.times import INTERVENTION_STATES, WAITING_STATES, Interval

ROBOTS = ("drape", "grasp1", "grasp2")
ACTION_COLOURS = {"roll": "tab:red", "transit": "tab:blue", "grasp": "tab:green",
                  "regrasp": "tab:olive", "reposition": "tab:cyan", "hold": "tab:purple",
                  "release": "tab:brown", "wait": "0.85"}  # fmt: skip
STEP_COLOURS = {"grasp": "tab:green", "stroke": "tab:red", "retreat": "tab:blue"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    _plt().close(fig)
    return buf.getvalue()


def _shade_states(ax, states: list[Interval], t0: float) -> None:
    for iv in states:
        if iv.what in INTERVENTION_STATES:
            ax.axvspan(iv.t0_s - t0, iv.t1_s - t0, color="tab:red", alpha=0.12, lw=0)
        elif iv.what in WAITING_STATES:
            ax.axvspan(iv.t0_s - t0, iv.t1_s - t0, color="gold", alpha=0.25, lw=0)


def timeline(schedule: list[dict] | None, motions: dict[str, list[Interval]],
             attempts: list[Interval], states: list[Interval], t0: float) -> bytes:  # fmt: skip
    """Per robot the planned schedule above what it executed; steps and holds on top.

    Times from the ply's start ``t0`` (executed) and from the plan's 0 (planned).
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 4.2))
    lanes, y = [], 0
    for role in reversed(ROBOTS):
        for e in motions.get(role, []):
            kind = e.what.split("-")[-1].rstrip("0123456789")
            ax.broken_barh([(e.t0_s - t0, max(e.duration_s, 0.05))], (y + 0.1, 0.8),
                           color=STEP_COLOURS.get(kind, "0.5"))  # fmt: skip
        lanes.append(f"{role} executed")
        y += 1
        for e in schedule or []:
            if e["robot"] == role:
                ax.broken_barh([(e["t0_s"], e["t1_s"] - e["t0_s"])], (y + 0.1, 0.8),
                               color=ACTION_COLOURS.get(e["action"], "0.5"))  # fmt: skip
        lanes.append(f"{role} planned")
        y += 1
    for a in attempts:
        kind = a.what.split(" ")[0].split("-")[-1].rstrip("0123456789")
        ax.broken_barh([(a.t0_s - t0, max(a.duration_s, 0.05))], (y + 0.1, 0.8),
                       color=STEP_COLOURS.get(kind, "0.5"),
                       hatch="//" if a.what.endswith("(cut)") else None)  # fmt: skip
    lanes.append("steps executed")
    _shade_states(ax, states, t0)
    ax.set_yticks([k + 0.5 for k in range(len(lanes))], lanes)
    ax.set_xlabel("time from the ply's start, s (planned: from the plan's 0)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in ACTION_COLOURS.values()]
    handles += [plt.Rectangle((0, 0), 1, 1, color=c, alpha=a) for c, a in
                (("tab:red", 0.12), ("gold", 0.25))]  # fmt: skip
    labels = [*ACTION_COLOURS, "held (intervention)", "suspended (waiting)"]
    ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=10,
              fontsize=7, frameon=False)  # fmt: skip
    ax.set_title("planned against executed (executed motions coloured by their step: "
                 "green grasp, red stroke, blue retreat)", fontsize=9)  # fmt: skip
    fig.tight_layout()
    return _png(fig)


def telemetry(t_s: np.ndarray, force_n: np.ndarray, heater_c: np.ndarray,
              setpoint_c: np.ndarray, commanded_n: float | None,
              states: list[Interval], t0: float) -> bytes:  # fmt: skip
    """Roller force and heater temperature against time from the ply's start."""
    plt = _plt()
    fig, (a, b) = plt.subplots(2, 1, figsize=(11, 5), sharex=True)
    a.plot(t_s - t0, force_n, lw=0.7, color="tab:red", label="roller force")
    if commanded_n is not None:
        a.axhline(commanded_n, color="k", lw=0.8, ls="--", label="commanded")
    a.set_ylabel("force (N)")
    a.legend(loc="upper right", fontsize=8)
    b.plot(t_s - t0, heater_c, lw=0.9, color="tab:orange", label="air temperature")
    b.plot(t_s - t0, setpoint_c, lw=0.8, ls="--", color="k", label="set-point")
    b.set_ylabel("heater (deg C)")
    b.set_xlabel("time from the ply's start, s (shaded: held red, suspended yellow)")
    b.legend(loc="lower right", fontsize=8)
    for ax in (a, b):
        _shade_states(ax, states, t0)
    fig.tight_layout()
    return _png(fig)


def stroke_forces(strokes: dict, commanded_n: float | None) -> bytes:
    """Roller force per stroke (mean, std, min to max) from the summary."""
    plt = _plt()
    names = list(strokes)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(11, 3.5))
    ax.fill_between(x, [strokes[k]["min_n"] for k in names], [strokes[k]["max_n"] for k in names],
                    color="0.85", label="min to max")  # fmt: skip
    ax.errorbar(x, [strokes[k]["mean_n"] for k in names], yerr=[strokes[k]["std_n"] for k in names],
                fmt=".", ms=3, lw=0.8, label="mean +- std")  # fmt: skip
    if commanded_n is not None:
        ax.axhline(commanded_n, color="k", lw=0.8, ls="--", label="commanded")
    ax.set_xlabel("stroke, in the order rolled")
    ax.set_ylabel("roller force (N)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return _png(fig)


def ply_against_drape(planned: np.ndarray, laid: np.ndarray, tacked: np.ndarray,
                      stage: np.ndarray) -> bytes:  # fmt: skip
    """Plan view of the planned drape (by stage) and the laid ply (by deviation, mm)."""
    plt = _plt()
    dev_mm = np.linalg.norm(laid - planned, axis=-1) * 1e3
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.6))
    sc = a.scatter(planned[..., 0].ravel() * 1e3, planned[..., 1].ravel() * 1e3,
                   c=stage.ravel(), cmap="viridis", s=18)  # fmt: skip
    fig.colorbar(sc, ax=a, label="stage")
    a.set_title("planned drape: stage of each node", fontsize=9)
    m = tacked.ravel()
    sc2 = b.scatter(laid[..., 0].ravel()[m] * 1e3, laid[..., 1].ravel()[m] * 1e3,
                    c=dev_mm.ravel()[m], cmap="plasma", s=18, vmin=0,
                    vmax=max(1.0, float(dev_mm.ravel()[m].max()) if m.any() else 1.0))
    b.scatter(laid[..., 0].ravel()[~m] * 1e3, laid[..., 1].ravel()[~m] * 1e3, s=10,
              facecolors="none", edgecolors="0.6", label="not on the mold")  # fmt: skip
    fig.colorbar(sc2, ax=b, label="distance from the planned node (mm)")
    b.set_title("emulated ply as laid: nodes on the mold by deviation", fontsize=9)
    b.legend(loc="upper right", fontsize=8)
    for ax in (a, b):
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm, mold frame)")
        ax.set_ylabel("y (mm)")
    fig.tight_layout()
    return _png(fig)
