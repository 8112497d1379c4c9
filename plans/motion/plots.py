"""Pictures of timed motions (PNG via matplotlib's Agg backend): the cycle's timeline, the margins.

Plotting only: every function takes a schedule or sampled motion already computed and writes a file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: Robots that always get a row of the timeline, top to bottom; others follow in order seen.
_STANDARD_ROBOTS = ("drape", "grasp1", "grasp2")
#: A fixed, distinct colour per action (legend order).
_ACTION_COLOURS = {
    "roll": "tab:orange",
    "transit": "tab:blue",
    "regrasp": "tab:purple",
    "reposition": "tab:cyan",
    "grasp": "tab:pink",
    "hold": "tab:green",
    "release": "tab:brown",
    "wait": "0.82",
}
#: Colours for actions outside the list above, in order seen.
_EXTRA_COLOURS = ("tab:olive", "tab:red", "gold", "navy", "lime", "teal")
_JOINT_COLOURS = plt.get_cmap("tab10").colors[:7]


def _robot_order(names) -> list[str]:
    """The standard robots first, then the other names in the order they come."""
    extra = [n for n in dict.fromkeys(names) if n not in _STANDARD_ROBOTS]
    return [*_STANDARD_ROBOTS, *extra]


def plot_timeline(schedule: list[dict], cycle_time_s: float, path: str | Path) -> None:
    """Write a Gantt chart of the robots' actions on the shared clock.

    One row per robot (drape, grasp1, grasp2 from the top, other robots below), one colour per
    action, thin vertical lines at the stage starts (the earliest ``t0_s`` of each stage) with
    the stage number at the top, and a dashed line at the cycle time.

    Args:
        schedule: entries ``{"stage": int, "robot": str, "action": str, "t0_s": float,
            "t1_s": float}``; times in s on the shared clock.
        cycle_time_s: duration of the whole cycle (s).
        path: where the PNG goes.

    Raises:
        ValueError: if the schedule is empty, an entry lacks a key or ends before it starts.
    """
    if not schedule:
        raise ValueError("plot_timeline: the schedule is empty, there is nothing to draw")
    keys = ("stage", "robot", "action", "t0_s", "t1_s")
    for i, e in enumerate(schedule):
        missing = [k for k in keys if k not in e]
        if missing:
            raise ValueError(f"plot_timeline: schedule entry {i} lacks {', '.join(missing)}")
        if not float(e["t1_s"]) >= float(e["t0_s"]):
            raise ValueError(
                f"plot_timeline: schedule entry {i} ends before it starts "
                f"({e['t0_s']} s to {e['t1_s']} s)"
            )

    robots = _robot_order(str(e["robot"]) for e in schedule)
    row = {r: i for i, r in enumerate(robots)}
    colours = dict(_ACTION_COLOURS)
    for a in dict.fromkeys(str(e["action"]) for e in schedule):
        if a not in colours:
            colours[a] = _EXTRA_COLOURS[(len(colours) - len(_ACTION_COLOURS)) % len(_EXTRA_COLOURS)]
    # (robot, action) -> [(start, width), ...]: one broken_barh call each.
    bars: dict[tuple[str, str], list[tuple[float, float]]] = {}
    stage_t0: dict[int, float] = {}
    for e in schedule:
        t0, t1 = float(e["t0_s"]), float(e["t1_s"])
        bars.setdefault((str(e["robot"]), str(e["action"])), []).append((t0, t1 - t0))
        s = int(e["stage"])
        stage_t0[s] = min(t0, stage_t0.get(s, np.inf))
    t_end = max(float(cycle_time_s), max(float(e["t1_s"]) for e in schedule))
    t_start = min(0.0, min(float(e["t0_s"]) for e in schedule))

    fig, ax = plt.subplots(figsize=(12, 4), dpi=110)
    height = 0.7
    for (robot, action), xr in bars.items():
        c = colours[action]
        # An edge of the face colour keeps sub-pixel entries visible among hundreds.
        ax.broken_barh(
            xr,
            (row[robot] - height / 2, height),
            facecolors=c,
            edgecolors=c,
            linewidth=0.3,
        )
    for s, t in sorted(stage_t0.items()):
        ax.axvline(t, color="0.3", lw=0.6, zorder=0)
        ax.text(
            t,
            0.985,
            f" {s}",
            transform=ax.get_xaxis_transform(),
            ha="left",
            va="top",
            fontsize=7,
            color="0.2",
        )
    ax.axvline(float(cycle_time_s), color="k", lw=1.0, ls="--", zorder=0)

    ax.set_yticks(range(len(robots)), robots)
    # Drape on top; the extra half row above leaves room for the stage numbers.
    ax.set_ylim(len(robots) - 0.5, -1.1)
    ax.set_xlim(t_start, t_end + 0.01 * (t_end - t_start or 1.0))
    ax.set_xlabel("time (s)")
    ax.grid(axis="x", color="0.9", lw=0.5)
    ax.set_axisbelow(True)
    present = {str(e["action"]) for e in schedule}
    handles = [
        plt.Rectangle((0, 0), 1, 1, facecolor=colours[a], edgecolor="none")
        for a in colours
        if a in present
    ]
    ax.legend(
        handles,
        [a for a in colours if a in present],
        loc="upper left",
        bbox_to_anchor=(1.005, 1.0),
        fontsize=8,
        frameon=False,
    )
    ax.set_title(
        f"Cycle timeline: {len(schedule)} actions, {len(stage_t0)} stages, cycle time "
        f"{cycle_time_s:.1f} s ({cycle_time_s / 60.0:.2f} min); stage numbers at the top",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _envelope(t, y, bins: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Decimate ``y(t)`` for drawing, keeping its peaks: the maximum of ``y`` per time bin.

    The span of ``t`` is cut into ``bins`` equal bins; the result has the centre and the
    maximum (NaN ignored; NaN where a bin holds only NaN) of every bin that holds a sample.
    Pass absolute values to keep the peaks of both signs. A series of at most ``bins`` samples
    comes back as it is.

    Args:
        t: sample times (n,) s, in any order; samples at non-finite times are dropped.
        y: values (n,) or (n, k).
        bins: number of bins over the span of ``t``.

    Returns:
        Bin centres (b,) and per-bin maxima (b,) or (b, k), b <= bins.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float)
    if y.shape[:1] != t.shape:
        raise ValueError(f"_envelope: t has {t.size} samples but y has shape {y.shape}")
    if bins < 1:
        raise ValueError("_envelope: bins must be at least 1")
    keep = np.isfinite(t)
    t, y = t[keep], y[keep]
    if t.size <= bins:
        return t.copy(), y.copy()
    lo, hi = float(t.min()), float(t.max())
    width = (hi - lo) / bins
    if width <= 0.0:
        idx = np.zeros(t.size, dtype=np.intp)
    else:
        idx = np.clip(((t - lo) / width).astype(np.intp), 0, bins - 1)
    if np.any(idx[1:] < idx[:-1]):
        order = np.argsort(idx, kind="stable")
        idx, y = idx[order], y[order]
    starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
    with np.errstate(invalid="ignore"):
        peaks = np.fmax.reduceat(y, starts, axis=0)
    return lo + (idx[starts] + 0.5) * width, peaks


def _robot_ratios(name: str, data: dict, qd_max: np.ndarray, qdd_max: np.ndarray):
    """Time (n,) and the ratios |qd| / qd_max and |qdd| / qdd_max (n, 7) of one robot."""
    try:
        t = np.asarray(data["t"], dtype=float).reshape(-1)
        qd = np.asarray(data["qd"], dtype=float)
        qdd = np.asarray(data["qdd"], dtype=float)
    except KeyError as exc:
        raise ValueError(f"plot_motion: samples of {name!r} lack {exc.args[0]!r}") from None
    n = t.size
    for key, arr, lim in (("qd", qd, qd_max), ("qdd", qdd, qdd_max)):
        if arr.shape != (n, lim.size):
            raise ValueError(
                f"plot_motion: {name!r} {key} has shape {arr.shape}, expected ({n}, {lim.size})"
            )
    return t, np.abs(qd) / qd_max, np.abs(qdd) / qdd_max


def _peak(r: np.ndarray) -> float:
    """The largest finite value of ``r`` (NaN if there is none)."""
    finite = r[np.isfinite(r)]
    return float(finite.max()) if finite.size else float("nan")


def _draw_ratios(ax, t, ratio, bins: int, what: str, robot: str, legend: bool) -> None:
    """Seven joint ratio lines against the limit line at 1."""
    tc, env = _envelope(t, ratio, bins)
    for j in range(ratio.shape[1]):
        ax.plot(tc, env[:, j], lw=0.6, color=_JOINT_COLOURS[j % 7], label=f"J{j + 1}")
    ax.axhline(1.0, color="red", ls="--", lw=1.0, label="limit")
    peak = _peak(ratio)
    if np.isfinite(peak):
        j = int(np.nanargmax(np.where(np.isfinite(ratio), ratio, -np.inf).max(axis=0))) + 1
        ax.set_title(f"{robot}: max {what} {peak:.2f} of limit (J{j})", fontsize=9)
    else:
        ax.set_title(f"{robot}: no {what} samples", fontsize=9)
    # Headroom above the limit line for the legend.
    ax.set_ylim(0.0, max(1.35, 1.05 * peak) if np.isfinite(peak) else 1.35)
    if legend:
        ax.legend(fontsize=6, ncol=4, loc="upper right", framealpha=0.8)


def _motion_figsize(n_robots: int, with_tcp: bool) -> tuple[float, float]:
    """Figure size (in) of :func:`plot_motion`: 4.5 in per robot column, 2.8 in per row."""
    rows = (2 if n_robots else 0) + with_tcp
    return max(9.0, 4.5 * n_robots), 2.8 * rows + 0.4


def plot_motion(
    samples: dict, limits: Any, speed_cap_mps: float, path: str | Path, bins: int = 2000
) -> None:
    """Write the motion margins: joint speed and acceleration over their limits, roller speed.

    One column per robot: top, ``|qd_j| / qd_max_j`` of the seven joints over time; middle,
    ``|qdd_j| / qdd_max_j``; each with a red dashed line at 1 (the limit) and the largest ratio
    in the title. If ``samples`` holds ``"tcp"``, a bottom panel shows the roller (TCP) speed
    in mm/s against the dashed cap. Long series are drawn as per-bin maxima, so no peak is lost.

    Args:
        samples: robot name -> ``{"t": (n,) s, "qd": (n, 7) rad/s, "qdd": (n, 7) rad/s^2}``;
            optionally ``"tcp"`` -> ``{"t": (m,) s, "speed_mps": (m,) m/s}``, NaN where the
            draping robot is not rolling.
        limits: anything with ``qd_max`` (rad/s) and ``qdd_max`` (rad/s^2), arrays (7,),
            e.g. :class:`plans.motion.limits.MotionLimits`.
        speed_cap_mps: the roller speed cap (m/s).
        path: where the PNG goes.
        bins: number of time bins the drawn curves are decimated to.

    Raises:
        ValueError: if there is nothing to draw, a limit is not positive, or shapes disagree.
    """
    qd_max = np.asarray(limits.qd_max, dtype=float).reshape(-1)
    qdd_max = np.asarray(limits.qdd_max, dtype=float).reshape(-1)
    for name, lim in (("qd_max", qd_max), ("qdd_max", qdd_max)):
        if not np.all(lim > 0.0):
            raise ValueError(f"plot_motion: limits.{name} must be positive, got {lim}")
    robots = [r for r in _robot_order(samples) if r in samples and r != "tcp"]
    tcp = samples.get("tcp")
    if not robots and tcp is None:
        raise ValueError("plot_motion: no samples, there is nothing to draw")

    ncols = max(1, len(robots))
    nrows = 2 + (tcp is not None) if robots else 1
    fig = plt.figure(figsize=_motion_figsize(len(robots), tcp is not None), dpi=110)
    gs = fig.add_gridspec(nrows, ncols)
    spans = []
    for c, robot in enumerate(robots):
        t, rv, ra = _robot_ratios(robot, samples[robot], qd_max, qdd_max)
        spans.append(t[np.isfinite(t)])
        ax_v = fig.add_subplot(gs[0, c])
        ax_a = fig.add_subplot(gs[1, c], sharex=ax_v)
        _draw_ratios(ax_v, t, rv, bins, "speed", robot, legend=c == 0)
        _draw_ratios(ax_a, t, ra, bins, "acceleration", robot, legend=False)
        ax_a.set_xlabel("time (s)")
        if c == 0:
            ax_v.set_ylabel("|qd| / qd_max")
            ax_a.set_ylabel("|qdd| / qdd_max")

    if tcp is not None:
        try:
            tt = np.asarray(tcp["t"], dtype=float).reshape(-1)
            v = np.asarray(tcp["speed_mps"], dtype=float).reshape(-1)
        except KeyError as exc:
            raise ValueError(f"plot_motion: samples of 'tcp' lack {exc.args[0]!r}") from None
        if v.shape != tt.shape:
            raise ValueError(f"plot_motion: tcp speed_mps has {v.size} samples but t has {tt.size}")
        ax = fig.add_subplot(gs[nrows - 1, :])
        # The whole motion's time span, so rolling shows where it falls in the cycle.
        span = np.concatenate([*spans, tt[np.isfinite(tt)]])
        if span.size and span.max() > span.min():
            pad = 0.02 * (span.max() - span.min())
            ax.set_xlim(span.min() - pad, span.max() + pad)
        tc, env = _envelope(tt, np.abs(v) * 1e3, bins)
        ax.plot(tc, env, lw=0.8, color="tab:orange", label="roller speed")
        cap_mm = speed_cap_mps * 1e3
        ax.axhline(cap_mm, color="red", ls="--", lw=1.0, label=f"cap {cap_mm:.0f} mm/s")
        peak = _peak(np.abs(v)) * 1e3
        if np.isfinite(peak):
            ax.set_title(
                f"roller (TCP) speed while rolling: max {peak:.1f} mm/s, "
                f"{peak / cap_mm:.2f} of the cap {cap_mm:.0f} mm/s",
                fontsize=9,
            )
            ax.set_ylim(0.0, 1.1 * max(cap_mm, peak))
        else:
            ax.set_title("roller (TCP) speed: no rolling in these samples", fontsize=9)
            ax.set_ylim(0.0, 1.1 * cap_mm)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("speed (mm/s)")
        ax.legend(fontsize=7, loc="lower right", framealpha=0.8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
